//! Limits on what outside input (flags, metadata, file headers) may ask for (docs/reliability.md, "Counts
//! from outside"): one memory budget for planned allocations, the free space of an output's file system, a
//! thread cap and a cap on every file read. Each refusal names the number it would need.

use std::fs::File;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// Largest diffusion step count T: the tables are three f64 per step, and no schedule in use
/// needs more than a few thousand.
pub const MAX_TRAIN_STEPS: usize = 1_000_000;

/// Largest number of modes k (data labels, `--modes`): the separation report and the prior
/// compare every pair.
pub const MAX_MODES: usize = 4096;

/// The safetensors format's own limit on the JSON header.
pub const MAX_SAFETENSORS_HEADER: u64 = 100_000_000;

/// Threads per core `--threads` may ask for.
pub const THREADS_PER_CORE: usize = 4;

/// Bytes a run may plan to hold in memory: `DMC_MEMORY_BUDGET` (bytes) when set, else the
/// kernel's MemAvailable, else 16 GiB.
pub fn memory_budget() -> u64 {
    if let Some(v) = std::env::var("DMC_MEMORY_BUDGET").ok().and_then(|v| v.trim().parse().ok()) {
        return v;
    }
    let avail = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?.to_owned();
        line.split_whitespace().nth(1)?.parse::<u64>().ok()
    });
    avail.map_or(16 << 30, |kb| kb.saturating_mul(1024))
}

/// `n1 x n2 x .. x elem` bytes, `None` when the product overflows.
pub fn bytes_of(counts: &[usize], elem: usize) -> Option<u128> {
    counts.iter().try_fold(elem as u128, |acc, &c| acc.checked_mul(c as u128))
}

/// The refusal of a request whose buffers do not fit the memory budget, or `None` when they fit.
pub fn memory_refusal(what: &str, bytes: Option<u128>) -> Option<String> {
    let budget = memory_budget();
    match bytes {
        Some(b) if b <= budget as u128 => None,
        Some(b) => Some(format!("{what} needs {b} bytes of memory, more than the {budget} bytes available")),
        None => Some(format!("{what} needs more bytes of memory than a 128-bit count holds")),
    }
}

/// A usage error (exit 2) when `what`'s buffers of `bytes` exceed the memory budget.
pub fn check_memory(what: &str, bytes: Option<u128>) -> Result<()> {
    memory_refusal(what, bytes).map_or(Ok(()), |m| Err(Error::invalid(m)))
}

/// The most threads `--threads` may ask for: cores x [`THREADS_PER_CORE`].
pub fn max_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()) * THREADS_PER_CORE
}

/// Check a `--threads` value: at least 1, at most [`max_threads`].
pub fn check_threads(threads: Option<usize>) -> Result<()> {
    match threads {
        Some(0) => Err(Error::invalid("--threads must be at least 1")),
        Some(t) if t > max_threads() => Err(Error::invalid(format!(
            "--threads {t} is more than {} ({} per core on this machine)",
            max_threads(),
            THREADS_PER_CORE
        ))),
        _ => Ok(()),
    }
}

/// Bytes free for an unprivileged writer on the file system that will hold `path`.
pub fn free_space(path: &Path) -> Option<u64> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let st = rustix::fs::statvfs(dir).ok()?;
    Some(st.f_bavail.saturating_mul(st.f_frsize))
}

/// A runtime error (exit 1) when an output of `bytes` at `path` exceeds the free space of its
/// file system.
pub fn check_disk(path: &Path, bytes: Option<u128>) -> Result<()> {
    let Some(free) = free_space(path) else { return Ok(()) };
    match bytes {
        Some(b) if b <= free as u128 => Ok(()),
        Some(b) => Err(Error::io(
            path,
            std::io::Error::other(format!(
                "the output needs {b} bytes, more than the {free} bytes free there"
            )),
        )),
        None => Err(Error::io(path, std::io::Error::other("the output's size overflows"))),
    }
}

/// Read the whole file at `path`, refusing one larger than the memory budget (checked from its
/// length first, and while reading for pipes and devices, which report no length).
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    let io_err = |e| Error::io(path, e);
    let mut file = File::open(path).map_err(io_err)?;
    let meta = file.metadata().map_err(io_err)?;
    if meta.is_dir() {
        return Err(Error::io(path, std::io::Error::other("is a directory, not a file")));
    }
    read_capped(path, &mut file, meta.len(), &[])
}

/// Read a safetensors file: like [`read_file`], and the 8-byte header length is checked before
/// anything more is read, so `/dev/zero` or a random file is refused at once.
pub fn read_safetensors(path: &Path) -> Result<Vec<u8>> {
    let io_err = |e| Error::io(path, e);
    let mut file = File::open(path).map_err(io_err)?;
    let meta = file.metadata().map_err(io_err)?;
    if meta.is_dir() {
        return Err(Error::io(path, std::io::Error::other("is a directory, not a file")));
    }
    let mut prefix = [0u8; 8];
    let mut got = 0;
    while got < 8 {
        match file.read(&mut prefix[got..]).map_err(io_err)? {
            0 => break,
            r => got += r,
        }
    }
    if got == 8 {
        let n = u64::from_le_bytes(prefix);
        if !(2..=MAX_SAFETENSORS_HEADER).contains(&n) {
            return Err(Error::data(format!(
                "{}: not a safetensors file (header length {n} is outside 2..={MAX_SAFETENSORS_HEADER})",
                path.display()
            )));
        }
    }
    read_capped(path, &mut file, meta.len(), &prefix[..got])
}

fn read_capped(path: &Path, file: &mut File, len: u64, head: &[u8]) -> Result<Vec<u8>> {
    let budget = memory_budget();
    let too_big = |n: u64| {
        Error::data(format!(
            "{}: the file holds {n} bytes or more, more than the {budget} bytes of memory available",
            path.display()
        ))
    };
    if len > budget {
        return Err(too_big(len));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    bytes.extend_from_slice(head);
    let left = (budget + 1).saturating_sub(head.len() as u64);
    file.take(left).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > budget {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_are_checked() {
        assert_eq!(bytes_of(&[3, 4], 8), Some(96));
        assert_eq!(bytes_of(&[usize::MAX, usize::MAX, usize::MAX], 8), None);
        assert!(check_memory("x", Some(u128::MAX)).unwrap_err().to_string().contains("needs"));
        assert!(check_memory("x", None).is_err());
        assert!(check_memory("x", Some(1)).is_ok());
    }

    #[test]
    fn threads_are_capped() {
        assert!(check_threads(Some(0)).is_err());
        assert!(check_threads(Some(max_threads() + 1)).is_err());
        assert!(check_threads(Some(1)).is_ok() && check_threads(None).is_ok());
    }

    #[test]
    fn device_files_are_refused_by_their_prefix() {
        let e = read_safetensors(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("header length 0"), "{e}");
    }
}
