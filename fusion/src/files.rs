//! The vision input files of SPEC §5: `camera.toml` (intrinsics) and `target.toml` (LEDs in
//! the world frame, millimetres). Every error names the file, the line where there is one, and
//! what is wrong.

use crate::camera::Camera;
use crate::target::{Led, Target};
use nalgebra::Vector3;
use serde::de::DeserializeOwned;
use std::path::Path;

/// A file is unreadable or wrong.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The file cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// Not valid TOML, or not the expected keys.
    #[error("{path}:{line}: {message}")]
    Syntax {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Valid TOML with unusable values.
    #[error("{path}: {message}")]
    Content {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// Parses TOML text into `T`; `path` names it in errors, with the line of a syntax error.
pub fn parse_toml<T: DeserializeOwned>(text: &str, path: &str) -> Result<T, FileError> {
    toml::from_str(text).map_err(|e| {
        let line = e.span().map_or(1, |s| {
            text[..s.start.min(text.len())].matches('\n').count() + 1
        });
        FileError::Syntax {
            path: path.to_owned(),
            line,
            message: e.message().to_owned(),
        }
    })
}

/// Reads a file as text.
pub fn read(path: &Path) -> Result<String, FileError> {
    std::fs::read_to_string(path).map_err(|source| FileError::Io {
        path: path.display().to_string(),
        source,
    })
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    #[serde(default)]
    distortion: [f64; 5],
}

/// Parses a `camera.toml`.
pub fn parse_camera(text: &str, path: &str) -> Result<Camera, FileError> {
    let f: CameraFile = parse_toml(text, path)?;
    let bad = |message: String| FileError::Content {
        path: path.to_owned(),
        message,
    };
    if f.width == 0 || f.height == 0 || f.width > 32768 || f.height > 32768 {
        return Err(bad(format!(
            "image size {}×{} is not usable",
            f.width, f.height
        )));
    }
    for (name, v) in [("fx", f.fx), ("fy", f.fy)] {
        if !(v.is_finite() && v > 1.0) {
            return Err(bad(format!("{name} = {v}: a focal length in pixels, > 1")));
        }
    }
    for (name, v) in [("cx", f.cx), ("cy", f.cy)] {
        if !v.is_finite() {
            return Err(bad(format!("{name} = {v} is not a number")));
        }
    }
    if f.distortion.iter().any(|d| !d.is_finite()) {
        return Err(bad("distortion has a value that is not a number".into()));
    }
    Ok(Camera {
        width: f.width,
        height: f.height,
        fx: f.fx,
        fy: f.fy,
        cx: f.cx,
        cy: f.cy,
        distortion: f.distortion,
    })
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    name: String,
    led: Vec<LedEntry>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LedEntry {
    id: u32,
    x_mm: f64,
    y_mm: f64,
    z_mm: f64,
}

/// Parses a `target.toml`.
pub fn parse_target(text: &str, path: &str) -> Result<Target, FileError> {
    let f: TargetFile = parse_toml(text, path)?;
    let leds = f
        .led
        .iter()
        .map(|l| Led {
            id: l.id,
            position_m: Vector3::new(l.x_mm, l.y_mm, l.z_mm) * 1e-3,
        })
        .collect();
    Target::new(f.name, leds).map_err(|e| FileError::Content {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Reads a `camera.toml`.
pub fn load_camera(path: &Path) -> Result<Camera, FileError> {
    parse_camera(&read(path)?, &path.display().to_string())
}

/// Reads a `target.toml`.
pub fn load_target(path: &Path) -> Result<Target, FileError> {
    parse_target(&read(path)?, &path.display().to_string())
}

/// The text of a `target.toml` for `target`.
pub fn target_toml(target: &Target) -> String {
    let mut s = format!("name = {:?}\n", target.name);
    for l in &target.leds {
        s += &format!(
            "\n[[led]]\nid = {}\nx_mm = {:.3}\ny_mm = {:.3}\nz_mm = {:.3}\n",
            l.id,
            l.position_m[0] * 1e3,
            l.position_m[1] * 1e3,
            l.position_m[2] * 1e3
        );
    }
    s
}

/// The text of a `camera.toml` for `camera`.
pub fn camera_toml(c: &Camera) -> String {
    format!(
        "width = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\ndistortion = [{}, {}, {}, {}, {}]   # k1, k2, p1, p2, k3 (OpenCV order)\n",
        c.width, c.height, c.fx, c.fy, c.cx, c.cy,
        c.distortion[0], c.distortion[1], c.distortion[2], c.distortion[3], c.distortion[4]
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spec_examples_parse_and_round_trip() {
        let c = parse_camera(&camera_toml(&Camera::default()), "camera.toml").unwrap();
        assert_eq!(c, Camera::default());
        let t = Target::default();
        let back = parse_target(&target_toml(&t), "target.toml").unwrap();
        assert_eq!(back.leds.len(), 16);
        for (a, b) in t.leds.iter().zip(&back.leds) {
            assert_eq!(a.id, b.id);
            assert!((a.position_m - b.position_m).norm() < 1e-6);
        }
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_problem() {
        let e = parse_camera("width = 2560\nheight = \"big\"\n", "cam.toml").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("cam.toml:2:"), "{s}");
        let e = parse_camera(
            "width = 2560\nheight = 2048\nfx = -1\nfy = 3826\ncx = 1\ncy = 1\n",
            "cam.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("fx = -1"), "{e}");
        let e = parse_target(
            "name = \"T\"\n[[led]]\nid = 0\nx_mm = 0\ny_mm = 0\n",
            "t.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("z_mm"), "{e}");
        let two = "name = \"T\"\n[[led]]\nid = 0\nx_mm = 0.0\ny_mm = 0.0\nz_mm = 0.0\n\
                   [[led]]\nid = 0\nx_mm = 1.0\ny_mm = 0.0\nz_mm = 0.0\n";
        let e = parse_target(two, "t.toml").unwrap_err();
        assert!(e.to_string().contains("t.toml"), "{e}");
        assert!(matches!(
            load_camera(Path::new("/nonexistent/camera.toml")),
            Err(FileError::Io { .. })
        ));
    }
}
