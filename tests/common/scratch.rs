//! Scratch directories of tests, removed when a test ends well and kept when it fails. Also
//! used by the runtime crate's tests (`#[path]`), so that no test leaves files in the temp
//! directory.

/// An empty directory of this test process's own, `tag` telling tests apart: removed when
/// the [`Scratch`] is dropped, kept (its path on stderr) when the test fails.
pub fn scratch_dir(tag: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("agvloc-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("cannot create {}: {e}", d.display()));
    Scratch(d)
}

/// A test's scratch directory ([`scratch_dir`]); a path wherever a path is wanted. Declare it
/// before the processes that write into it: locals drop in reverse order, so they stop first.
pub struct Scratch(std::path::PathBuf);

impl std::ops::Deref for Scratch {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for Scratch {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept the failed test's files in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
