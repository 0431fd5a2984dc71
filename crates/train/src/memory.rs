//! The process's memory as Linux reports it (`/proc/self/status`): the resident set now
//! (`VmRSS`) and its peak (`VmHWM`), which `/proc/self/clear_refs` resets. On a CPU run this is
//! what a step's tensors cost (libtorch's CPU allocator hands freed blocks back to malloc, so
//! the peak is the step's high-water mark); on CUDA the device's own allocator counts instead.

/// `VmRSS` and `VmHWM` in bytes, when the platform reports them.
pub fn rss() -> Option<(u64, u64)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        let kib: u64 = line[name.len()..]
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()?;
        Some(kib * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Restarts the peak (`VmHWM`) at the current resident set; false where that is not possible.
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Bytes in GiB, MiB or KiB (whichever keeps the number at or above 1), for tables.
pub fn gib(bytes: u64) -> String {
    let b = bytes as f64;
    if b >= (1u64 << 30) as f64 {
        format!("{:.2} GiB", b / (1u64 << 30) as f64)
    } else if b >= (1u64 << 20) as f64 {
        format!("{:.1} MiB", b / (1u64 << 20) as f64)
    } else {
        format!("{:.1} KiB", b / 1024.0)
    }
}

/// `80GiB`, `80 GB`, `512MiB`, `1.5TiB` or plain bytes: binary units for `*iB`, decimal for
/// `*B`.
pub fn parse_bytes(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let value: f64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a size like 80GiB"))?;
    let scale = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "kib" => 1024.0,
        "mib" => 1024f64.powi(2),
        "gib" => 1024f64.powi(3),
        "tib" => 1024f64.powi(4),
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        "tb" => 1e12,
        other => {
            return Err(format!(
                "unknown size unit `{other}` in `{text}` (GiB, GB, MiB, ...)"
            ))
        }
    };
    Ok((value * scale) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_in_binary_and_decimal_units() {
        assert_eq!(parse_bytes("80GiB").unwrap(), 80 << 30);
        assert_eq!(parse_bytes("80 GB").unwrap(), 80_000_000_000);
        assert_eq!(parse_bytes("1.5MiB").unwrap(), 3 << 19);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert!(parse_bytes("80 parsecs").unwrap_err().contains("parsecs"));
        assert!(parse_bytes("GiB").is_err());
    }

    #[test]
    fn the_peak_is_read_and_reset() {
        let (now, peak) = rss().unwrap();
        assert!(now > 0 && peak >= now);
        // a touched 512 MiB block raises the peak; once freed, a reset brings it back down
        // (other tests of this binary allocate far less at the same time)
        let block = vec![1u8; 512 << 20];
        let (_, high) = rss().unwrap();
        assert!(
            high >= now + (400 << 20),
            "{high} after touching 512 MiB from {now}"
        );
        drop(std::hint::black_box(block));
        assert!(reset_peak());
        let (_, after) = rss().unwrap();
        assert!(
            after + (256 << 20) < high,
            "peak {after} after the reset, {high} before"
        );
    }
}
