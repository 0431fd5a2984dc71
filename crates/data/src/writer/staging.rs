//! A directory tree written beside its target and moved into place only when complete: the
//! writer fills `.<name>.partial-<pid>` in the target's parent (the same filesystem, so the
//! move is a rename), and [`Staged::commit`] renames it to the target — or, over an existing
//! tree, exchanges the two in one step, so the target path holds the old tree or the new one at
//! every instant. An error drops the partial tree; a killed process leaves it, and the next
//! writer to the same target removes it once no process of that pid runs.

use crate::{DataError, Result};
use std::path::{Path, PathBuf};

/// A partial tree a killed writer left beside the target, removed by [`Staged::begin`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemovedPartial {
    pub path: PathBuf,
    /// The process that was writing it.
    pub pid: u32,
}

pub struct Staged {
    target: PathBuf,
    partial: PathBuf,
    removed: Vec<RemovedPartial>,
    committed: bool,
}

impl Staged {
    /// Creates the partial directory for `target` (whose parent is created when missing),
    /// after removing the partial trees of writers that no longer run; one whose process still
    /// runs (another writer of the same target) is an error naming it.
    pub fn begin(target: &Path) -> Result<Self> {
        let name = target
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| DataError::format(target, "a dataset directory needs a UTF-8 name"))?;
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| DataError::io(&parent, e))?;
        let prefix = partial_prefix(name);
        let mut removed = Vec::new();
        for entry in std::fs::read_dir(&parent).map_err(|e| DataError::io(&parent, e))? {
            let entry = entry.map_err(|e| DataError::io(&parent, e))?;
            let file_name = entry.file_name();
            let Some(pid) = file_name
                .to_str()
                .and_then(|n| n.strip_prefix(&prefix))
                .and_then(leading_pid)
            else {
                continue;
            };
            let path = entry.path();
            if process_runs(pid) {
                return Err(DataError::format(
                    target,
                    format!(
                        "{} is being written by process {pid}, which still runs: another \
                         writer of this dataset; wait for it or stop it (or remove that \
                         directory if it is not a writer)",
                        path.display()
                    ),
                ));
            }
            std::fs::remove_dir_all(&path).map_err(|e| DataError::io(&path, e))?;
            removed.push(RemovedPartial { path, pid });
        }
        let partial = parent.join(format!("{prefix}{}", std::process::id()));
        std::fs::create_dir(&partial).map_err(|e| DataError::io(&partial, e))?;
        Ok(Self {
            target: target.to_owned(),
            partial,
            removed,
            committed: false,
        })
    }

    /// Where the tree is written until it is committed.
    pub fn path(&self) -> &Path {
        &self.partial
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    pub fn removed(&self) -> &[RemovedPartial] {
        &self.removed
    }

    /// Moves the complete tree to the target. A target that is missing or an empty directory
    /// is replaced by a rename; any other (a tree the caller checked may be replaced) is
    /// exchanged with the new tree atomically, then removed from where the partial tree was.
    /// Where the filesystem cannot exchange, the old tree is renamed aside first (the target
    /// is then missing between two renames) and removed after.
    pub fn commit(mut self) -> Result<()> {
        let (partial, target) = (self.partial.clone(), self.target.clone());
        let occupied = std::fs::read_dir(&target).is_ok_and(|mut d| d.next().is_some());
        if !occupied {
            std::fs::rename(&partial, &target).map_err(|e| DataError::io(&target, e))?;
            self.committed = true;
            return Ok(());
        }
        match exchange(&partial, &target) {
            Ok(()) => {
                // the old tree is at the partial path now
                self.committed = true;
                std::fs::remove_dir_all(&partial).map_err(|e| DataError::io(&partial, e))
            }
            Err(e) if exchange_unsupported(&e) => {
                let mut aside = partial.clone().into_os_string();
                aside.push(".old");
                let aside = PathBuf::from(aside);
                std::fs::rename(&target, &aside).map_err(|e| DataError::io(&target, e))?;
                if let Err(e) = std::fs::rename(&partial, &target) {
                    // put the old tree back; the new one is removed with `self`
                    let _ = std::fs::rename(&aside, &target);
                    return Err(DataError::io(&target, e));
                }
                self.committed = true;
                std::fs::remove_dir_all(&aside).map_err(|e| DataError::io(&aside, e))
            }
            Err(e) => Err(DataError::io(&target, e)),
        }
    }
}

impl Drop for Staged {
    /// An uncommitted tree is incomplete: nothing may find it later.
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.partial);
        }
    }
}

/// `.<name>.partial-`: the name of a partial tree of `name`, before the writer's pid.
fn partial_prefix(name: &str) -> String {
    format!(".{name}.partial-")
}

/// The pid a partial tree's name continues with (`1234` or `1234.old`).
fn leading_pid(rest: &str) -> Option<u32> {
    let digits = rest.split('.').next()?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Whether a process `pid` runs (this one included); where that cannot be told, it is taken
/// to run, so that no live writer's tree is removed.
fn process_runs(pid: u32) -> bool {
    #[cfg(unix)]
    {
        let Ok(pid) = libc::pid_t::try_from(pid) else {
            return true;
        };
        // SAFETY: signal 0 only checks that the process exists and may be signalled
        if unsafe { libc::kill(pid, 0) } == 0 {
            return true;
        }
        // EPERM: it exists, as another user's
        std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// Swaps the trees at `a` and `b` in one step (Linux `renameat2(RENAME_EXCHANGE)`).
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    #[cfg(any(target_os = "linux", target_os = "android"))]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = |p: &Path| {
            std::ffi::CString::new(p.as_os_str().as_bytes())
                .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
        };
        let (a, b) = (c(a)?, c(b)?);
        // SAFETY: two NUL-terminated paths relative to the working directory
        let rc = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                a.as_ptr(),
                libc::AT_FDCWD,
                b.as_ptr(),
                libc::RENAME_EXCHANGE as _,
            )
        };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    }
    #[cfg(not(any(target_os = "linux", target_os = "android")))]
    {
        let _ = (a, b);
        Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
    }
}

/// Whether `exchange` failed because the system or filesystem has no atomic exchange.
fn exchange_unsupported(e: &std::io::Error) -> bool {
    #[cfg(unix)]
    if matches!(
        e.raw_os_error(),
        Some(libc::EINVAL | libc::ENOSYS | libc::EOPNOTSUPP)
    ) {
        return true;
    }
    e.kind() == std::io::ErrorKind::Unsupported
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_names_carry_the_pid() {
        assert_eq!(partial_prefix("demos"), ".demos.partial-");
        assert_eq!(leading_pid("1234"), Some(1234));
        assert_eq!(leading_pid("1234.old"), Some(1234));
        for bad in ["", "x12", "12x", ".old"] {
            assert_eq!(leading_pid(bad), None, "{bad}");
        }
        assert!(process_runs(std::process::id()));
    }
}
