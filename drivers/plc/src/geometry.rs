//! `agv.toml`: where the four wheels are, relative to the control centre.
//!
//! ```toml
//! [[wheel]]
//! name = "FL"
//! x_mm = 2000.0   # forward of the control centre
//! y_mm = 800.0    # left of it
//! # … FR, RL, RR
//! ```

use agvloc_fusion::kinematics::Geometry;
use std::path::Path;

/// The geometry file is unreadable or wrong: every message names the file, and the line where
/// there is one (the same errors as the vision files').
pub type GeometryFileError = agvloc_fusion::files::FileError;

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    wheel: Vec<WheelEntry>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct WheelEntry {
    name: String,
    x_mm: f64,
    y_mm: f64,
}

/// Parses the text of an `agv.toml`; `path` names it in errors.
pub fn parse(text: &str, path: &str) -> Result<Geometry, GeometryFileError> {
    let file: File = agvloc_fusion::files::parse_toml(text, path)?;
    let content = |message: String| GeometryFileError::Content {
        path: path.to_owned(),
        message,
    };
    let mut positions = [None; 4];
    for w in &file.wheel {
        let i = ["FL", "FR", "RL", "RR"]
            .iter()
            .position(|n| *n == w.name)
            .ok_or_else(|| content(format!("wheel name {:?}: use FL, FR, RL, RR", w.name)))?;
        if positions[i]
            .replace((w.x_mm * 1e-3, w.y_mm * 1e-3))
            .is_some()
        {
            return Err(content(format!("wheel {} appears twice", w.name)));
        }
    }
    let mut p = [(0.0, 0.0); 4];
    for (i, name) in ["FL", "FR", "RL", "RR"].iter().enumerate() {
        p[i] = positions[i].ok_or_else(|| content(format!("wheel {name} is missing")))?;
    }
    Geometry::new(p).map_err(|e| content(e.to_string()))
}

/// Reads and parses `agv.toml` at `path`.
pub fn load(path: &Path) -> Result<Geometry, GeometryFileError> {
    let name = path.display().to_string();
    let text = agvloc_fusion::files::read(path)?;
    parse(&text, &name)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[[wheel]]
name = "FL"
x_mm = 2000.0
y_mm = 800.0
[[wheel]]
name = "FR"
x_mm = 2000.0
y_mm = -800.0
[[wheel]]
name = "RL"
x_mm = -2000.0
y_mm = 800.0
[[wheel]]
name = "RR"
x_mm = -2000.0
y_mm = -800.0
"#;

    #[test]
    fn a_good_file_gives_metres() {
        let g = parse(GOOD, "agv.toml").unwrap();
        assert_eq!(g.wheels[1].name, "FR");
        assert_eq!((g.wheels[1].x_m, g.wheels[1].y_m), (2.0, -0.8));
    }

    #[test]
    fn errors_name_the_file_and_line() {
        let bad = GOOD.replace(
            "y_mm = -800.0\n[[wheel]]\nname = \"RL\"",
            "y_mm = oops\n[[wheel]]\nname = \"RL\"",
        );
        let e = parse(&bad, "agv.toml").unwrap_err().to_string();
        assert!(e.starts_with("agv.toml:9:"), "{e}");
        let e = parse(&GOOD.replace("\"RR\"", "\"RX\""), "agv.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("agv.toml") && e.contains("RX"), "{e}");
        let e = parse(&GOOD.replace("\"RR\"", "\"RL\""), "agv.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
        let e = parse(
            &GOOD.replace(
                "x_mm = 2000.0\ny_mm = 800.0",
                "x_mm = 2000.0\ny_mm = 800.0\nz_mm = 1.0",
            ),
            "a.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("a.toml:"), "{e}");
    }
}
