//! Which daemon holds a bus domain: `agvloc run` claims its domain while it runs (a lock file
//! under `/tmp/agvloc-run/`, locked with `flock` for as long as the process lives, so a daemon
//! killed with SIGKILL leaves no claim behind). A second daemon on the same domain is refused,
//! and simulated sources can see that a production daemon is there (`mock plc` will not send
//! to its PLC port unless told to).

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::PathBuf;

/// What a claim says about its daemon.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ClaimInfo {
    /// The daemon's process.
    pub pid: u32,
    /// The bus domain.
    pub domain: String,
    /// Where its PLC node listens (`udp://…`), if it has one.
    pub plc_listen: Option<String>,
    /// Where its gateway serves, if it has one.
    pub gateway_bind: Option<String>,
}

/// A held claim; released when dropped (or when the process ends, however it ends).
#[derive(Debug)]
pub struct Claim {
    _file: File,
}

// The file is never removed: removing it while it is locked would let a second daemon lock
// the old file while a third creates a new one. The lock goes with the process; a file left
// behind is unlocked, and [`holder`] reads it as nobody's.

/// The folder of the claims.
pub fn claims_dir() -> PathBuf {
    std::env::temp_dir().join("agvloc-run")
}

fn path_of(domain: &str) -> PathBuf {
    claims_dir().join(format!("{domain}.json"))
}

fn lock(file: &File, exclusive: bool) -> bool {
    let op = if exclusive {
        libc::LOCK_EX
    } else {
        libc::LOCK_SH
    } | libc::LOCK_NB;
    // SAFETY: flock(2) on a file descriptor this process owns.
    unsafe { libc::flock(file.as_raw_fd(), op) == 0 }
}

/// Claims `info.domain` for this process; the error names the daemon that holds it.
pub fn claim(info: &ClaimInfo) -> anyhow::Result<Claim> {
    let dir = claims_dir();
    if !dir.exists() {
        std::fs::create_dir_all(&dir)?;
        // Anyone's claims in one folder, as in /tmp: an engineer's rehearsal first must not
        // lock the service user out (sticky: nobody removes another's file).
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o1777));
    }
    let path = path_of(&info.domain);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)?;
    {
        // Whoever runs next (the service user after an engineer) can open it too.
        use std::os::unix::fs::PermissionsExt;
        let _ = file.set_permissions(std::fs::Permissions::from_mode(0o666));
    }
    if !lock(&file, true) {
        let held = holder(&info.domain);
        anyhow::bail!(
            "bus domain `{}` is held by another agvloc run (pid {}): one daemon per domain",
            info.domain,
            held.map_or_else(|| "?".to_owned(), |h| h.pid.to_string())
        );
    }
    file.set_len(0)?;
    file.rewind()?;
    file.write_all(serde_json::to_string(info)?.as_bytes())?;
    file.flush()?;
    Ok(Claim { _file: file })
}

/// The daemon holding `domain`, if one runs.
pub fn holder(domain: &str) -> Option<ClaimInfo> {
    let mut file = File::open(path_of(domain)).ok()?;
    if lock(&file, false) {
        return None; // nobody holds it: a file left behind
    }
    let mut text = String::new();
    file.read_to_string(&mut text).ok()?;
    serde_json::from_str(&text).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_domain_is_held_once_and_released_with_its_claim() {
        let domain = format!("claim-test-{}", std::process::id());
        let info = ClaimInfo {
            pid: std::process::id(),
            domain: domain.clone(),
            plc_listen: Some("udp://0.0.0.0:30100".into()),
            gateway_bind: None,
        };
        assert_eq!(holder(&domain), None);
        let c = claim(&info).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(holder(&domain), Some(info.clone()));
        // flock is per open file: a second claim, even from this process, is refused.
        let second = claim(&info);
        assert!(second.is_err_and(|e| e.to_string().contains("held by another")));
        drop(c);
        assert_eq!(holder(&domain), None);
    }
}
