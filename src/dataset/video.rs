//! Video frames through an installed `ffmpeg` binary.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use super::error::{DatasetError, Result};

/// The `ffmpeg` executable on the search path `path` (a `PATH`-style list), if any.
pub fn find_ffmpeg_in(path: &OsStr) -> Option<PathBuf> {
    std::env::split_paths(path)
        .map(|dir| {
            dir.join(if cfg!(windows) {
                "ffmpeg.exe"
            } else {
                "ffmpeg"
            })
        })
        .find(|p| is_executable(p))
}

/// The `ffmpeg` on this process's `PATH`.
pub fn find_ffmpeg() -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| find_ffmpeg_in(&p))
}

fn is_executable(p: &Path) -> bool {
    let Ok(meta) = std::fs::metadata(p) else {
        return false;
    };
    if !meta.is_file() {
        return false;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        meta.permissions().mode() & 0o111 != 0
    }
    #[cfg(not(unix))]
    {
        true
    }
}

/// Decodes the frame at `timestamp_s` of `file` to HWC RGB8 and checks its size.
pub fn decode_frame(
    ffmpeg: &Path,
    feature: &str,
    frame: usize,
    file: &Path,
    timestamp_s: f64,
    height: u32,
    width: u32,
) -> Result<Vec<u8>> {
    let err = |msg: String| DatasetError::Video {
        feature: feature.to_string(),
        frame,
        path: file.to_path_buf(),
        msg,
    };
    if !file.is_file() {
        return Err(err("the video file does not exist".into()));
    }
    let out = Command::new(ffmpeg)
        .args(["-nostdin", "-v", "error", "-ss"])
        .arg(format!("{timestamp_s:.6}"))
        .arg("-i")
        .arg(file)
        .args(["-frames:v", "1", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| err(format!("cannot run {}: {e}", ffmpeg.display())))?;
    if !out.status.success() {
        return Err(err(format!(
            "ffmpeg failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    let expected = height as usize * width as usize * 3;
    if out.stdout.len() != expected {
        return Err(err(format!(
            "ffmpeg returned {} bytes at t={timestamp_s}s, expected {height}x{width}x3 = {expected}",
            out.stdout.len()
        )));
    }
    Ok(out.stdout)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolver_finds_nothing_in_an_empty_dir() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(find_ffmpeg_in(dir.path().as_os_str()), None);
    }

    #[cfg(unix)]
    #[test]
    fn resolver_finds_an_executable_and_skips_a_plain_file() {
        use std::os::unix::fs::PermissionsExt;
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        std::fs::write(a.path().join("ffmpeg"), "not executable").unwrap();
        let exe = b.path().join("ffmpeg");
        std::fs::write(&exe, "#!/bin/sh\n").unwrap();
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
        let path = std::env::join_paths([a.path(), b.path()]).unwrap();
        assert_eq!(find_ffmpeg_in(&path), Some(exe));
    }
}
