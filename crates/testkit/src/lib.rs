//! Test-only helpers shared by the workspace's test suites (a dev-dependency, never linked into
//! a binary).
//!
//! Some tests need something outside the repository: the FFmpeg tools, a Python venv built from
//! PyPI. Locally a missing prerequisite prints `SKIP: …` and the test passes, so a machine
//! without FFmpeg can still run the rest. With [`REQUIRE_ALL`] set (CI sets it) the same
//! situation fails the test, naming it and what is missing: a green CI run has run everything.
//! [`Venv`] builds the Python venvs such tests run their scripts in.

use std::ffi::OsStr;
use std::fmt::Display;
use std::panic::Location;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The environment variable that turns a missing prerequisite into a test failure. Any value
/// but empty and `0` counts as set.
pub const REQUIRE_ALL: &str = "DUALCOT_REQUIRE_ALL";

/// Whether [`REQUIRE_ALL`] is set.
pub fn require_all() -> bool {
    std::env::var_os(REQUIRE_ALL).is_some_and(|v| !v.is_empty() && v != "0")
}

/// The running test as `file: name` (libtest names each test's thread after the test).
fn test_name(at: &Location<'_>) -> String {
    let thread = std::thread::current();
    format!(
        "{}: {}",
        at.file(),
        thread.name().unwrap_or("<unnamed test thread>")
    )
}

/// What to do when the test's prerequisite `missing` is absent: with [`REQUIRE_ALL`] set,
/// panic (the test fails and says what is missing); otherwise print `SKIP: …` and return, for
/// the caller to return too.
#[track_caller]
pub fn skip(missing: impl Display) {
    let test = test_name(Location::caller());
    if require_all() {
        panic!(
            "{test}: missing prerequisite: {missing} ({REQUIRE_ALL} is set, so this fails \
             instead of skipping)"
        );
    }
    println!("SKIP: {test}: {missing}");
}

/// `Some(value)` when the prerequisite is there (`Ok`); otherwise [`skip`]s with the error as
/// what is missing, and gives `None`.
#[track_caller]
pub fn require<T, E: Display>(prerequisite: Result<T, E>) -> Option<T> {
    match prerequisite {
        Ok(v) => Some(v),
        Err(missing) => {
            skip(missing);
            None
        }
    }
}

/// `true` when `present`; otherwise [`skip`]s with `missing` and gives `false`.
#[track_caller]
pub fn require_that(present: bool, missing: impl Display) -> bool {
    if !present {
        skip(missing);
    }
    present
}

/// Runs `cmd`; its stdout and stderr together, or why it could not run or failed.
pub fn run(cmd: &mut Command) -> Result<String, String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    if out.status.success() {
        Ok(text)
    } else {
        Err(format!("{cmd:?} failed ({}):\n{text}", out.status))
    }
}

/// A Python venv for a test, kept at `dir` across runs.
pub struct Venv<'a> {
    /// Where the venv lives (a cargo target dir's `CARGO_TARGET_TMPDIR`).
    pub dir: PathBuf,
    /// The interpreter that creates it (`python3`).
    pub base: &'a OsStr,
    /// Site-packages directories of other environments the venv also imports from (a `.pth`
    /// file), after its own.
    pub borrow: Vec<PathBuf>,
    /// The arguments of its one `pip install`.
    pub install: Vec<String>,
    /// Anything else that, when it changes, calls for a new venv (a requirements file's text).
    pub key: String,
}

impl Venv<'_> {
    /// The venv's python, the venv created first unless a complete one with the same contents is
    /// already at `dir`. `Err` names a missing prerequisite (the base interpreter, its venv
    /// module or pip); a failing `pip install` panics, as a test failure of its own.
    pub fn python(&self) -> Result<PathBuf, String> {
        let python = self.dir.join("bin").join("python");
        let marker = self.dir.join(".installed");
        let want = format!(
            "base {}\nborrow {:?}\ninstall {}\n{}",
            self.base.to_string_lossy(),
            self.borrow,
            self.install.join(" "),
            self.key
        );
        if std::fs::read_to_string(&marker).ok().as_deref() == Some(want.as_str())
            && python.exists()
        {
            return Ok(python);
        }
        let base = self.base.to_string_lossy();
        run(Command::new(self.base).arg("--version"))
            .map_err(|e| format!("the Python interpreter `{base}`: {e}"))?;
        let _ = std::fs::remove_dir_all(&self.dir);
        run(Command::new(self.base).args(["-m", "venv"]).arg(&self.dir))
            .map_err(|e| format!("the venv module of `{base}` (python3-venv): {e}"))?;
        if !self.borrow.is_empty() {
            let site = run(Command::new(&python).args([
                "-c",
                "import sysconfig; print(sysconfig.get_paths()['purelib'])",
            ]))
            .map_err(|e| format!("the new venv's python: {e}"))?;
            let lines: Vec<String> = self
                .borrow
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            let pth = Path::new(site.trim()).join("testkit-borrowed.pth");
            std::fs::write(&pth, lines.join("\n") + "\n")
                .unwrap_or_else(|e| panic!("writing {}: {e}", pth.display()));
        }
        run(Command::new(&python).args(["-m", "pip", "--version"]))
            .map_err(|e| format!("pip in a venv of `{base}`: {e}"))?;
        // pip failing here, with pip present, is a real failure, not a missing prerequisite
        if let Err(e) = run(Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(&self.install))
        {
            panic!("pip install {} failed:\n{e}", self.install.join(" "));
        }
        std::fs::write(&marker, &want)
            .unwrap_or_else(|e| panic!("writing {}: {e}", marker.display()));
        Ok(python)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One test touches the variable, so no other test of this crate sees it change.
    #[test]
    fn a_missing_prerequisite_skips_or_fails_by_the_variable() {
        std::env::remove_var(REQUIRE_ALL);
        assert!(!require_all());
        assert_eq!(require::<u8, _>(Err("the thing")), None);
        assert_eq!(require::<u8, &str>(Ok(3)), Some(3));
        assert!(!require_that(false, "the thing"));
        assert!(require_that(true, "the thing"));

        std::env::set_var(REQUIRE_ALL, "0");
        assert!(!require_all());
        std::env::set_var(REQUIRE_ALL, "1");
        assert!(require_all());
        let failure = std::panic::catch_unwind(|| require::<u8, _>(Err("the ffmpeg tools")))
            .expect_err("a missing prerequisite must fail when required");
        let message = failure
            .downcast_ref::<String>()
            .expect("a formatted panic message");
        assert!(message.contains("the ffmpeg tools"), "{message}");
        assert!(message.contains("crates/testkit/src/lib.rs"), "{message}");
        assert!(
            message.contains("a_missing_prerequisite_skips_or_fails_by_the_variable"),
            "{message}"
        );
        assert_eq!(require::<u8, &str>(Ok(3)), Some(3));
        std::env::remove_var(REQUIRE_ALL);
    }
}
