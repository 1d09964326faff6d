//! `agvloc targets`: whether the vision can tell a hall's targets apart, and layouts that it can
//! (docs/targets.md).

use super::print_json;
use agvloc_fusion::camera::Camera;
use agvloc_fusion::distinguish::{check_involving, irregular, CheckGrid, CheckReport, Confusion};
use agvloc_fusion::files;
use agvloc_fusion::target::{Target, MAX_TARGETS};
use agvloc_fusion::vision::VisionConfig;
use anyhow::{bail, Context};
use serde_json::json;
use std::path::PathBuf;

/// The target-set commands.
#[derive(Debug, clap::Subcommand)]
pub enum TargetsCommand {
    /// Check that the vision tells the targets apart: each seen from a grid of views, all its
    /// LEDs and random subsets, matched with no prediction against every target. Fails (exit
    /// 1) on any confusion.
    Check(CheckArgs),
    /// Draw new LED layouts that pass the check against the given targets (and each other):
    /// one target.toml per layout, in the board's own frame.
    Design(DesignArgs),
    /// Check a placement along a path: for each camera, which target the hand-over rule looks
    /// at along the way, where it hands over, and where no target is in view (exit 3 if
    /// anywhere).
    Coverage(CoverageArgs),
}

/// Options of `targets coverage`.
#[derive(Debug, clap::Args)]
pub struct CoverageArgs {
    /// The hall's targets.toml; every target needs its `facing_deg`.
    targets: PathBuf,
    /// The AGV's path: CSV `t_s,x_m,y_m,yaw_deg` of its control centre, times in order
    /// (interpolated between rows; the times reported are from its first row).
    #[arg(long)]
    path: PathBuf,
    /// A camera's rotation centre forward and left of the control centre, mm (once per
    /// camera: the front one, then the back one; they are numbered 0, 1 in that order).
    #[arg(
        long = "camera-mm",
        value_name = "X_MM,Y_MM",
        default_value = "2830,0",
        allow_hyphen_values = true
    )]
    cameras: Vec<String>,
    /// Camera–target distances vision works over, m.
    #[arg(
        long,
        value_name = "MIN,MAX",
        default_value = "3.5,10",
        allow_hyphen_values = true
    )]
    range_m: String,
    /// The largest view angle off a target's normal, degrees.
    #[arg(long, default_value_t = 45.0, allow_hyphen_values = true)]
    max_view_deg: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The grid of the check.
#[derive(Debug, clap::Args)]
pub struct GridArgs {
    /// camera.toml (default: the reference camera, 2560×2048, f = 3826 px).
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Camera–target distances of the views, m.
    #[arg(long, value_delimiter = ',', default_value = "3.5,5,7,10")]
    distances_m: Vec<f64>,
    /// The largest bearing off the board's normal, deg (views every --bearing-step-deg).
    #[arg(long, default_value_t = 50.0)]
    max_bearing_deg: f64,
    /// The step between bearings, deg.
    #[arg(long, default_value_t = 10.0)]
    bearing_step_deg: f64,
    /// Random subsets of the visible LEDs per view (partial occlusion), besides all of them.
    #[arg(long, default_value_t = 4)]
    subsets: usize,
    /// Centroid noise of the blobs, σ in px.
    #[arg(long, default_value_t = 0.1)]
    noise_px: f64,
    /// Seed of the subsets and the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

impl GridArgs {
    fn load(&self) -> anyhow::Result<(Camera, CheckGrid)> {
        let camera = match &self.camera {
            Some(p) => files::load_camera(p)?,
            None => Camera::default(),
        };
        let (max, step) = (self.max_bearing_deg, self.bearing_step_deg);
        if !(max.is_finite() && (0.0..=85.0).contains(&max)) {
            bail!("--max-bearing-deg {max}: 0 to 85");
        }
        if !(step.is_finite() && step >= 0.5) {
            bail!("--bearing-step-deg {step}: at least 0.5");
        }
        let n = (max / step).floor() as i64;
        let grid = CheckGrid {
            distances_m: self.distances_m.clone(),
            bearings_deg: (-n..=n).map(|k| k as f64 * step).collect(),
            subsets: self.subsets,
            noise_px: self.noise_px,
            seed: self.seed,
        };
        grid.validate().map_err(anyhow::Error::msg)?;
        Ok((camera, grid))
    }
}

/// Options of `targets check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// targets.toml files, or target.toml files (a target.toml alone takes the lowest id no
    /// other target has, in the order given).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    grid: GridArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `targets design`.
#[derive(Debug, clap::Args)]
pub struct DesignArgs {
    /// How many layouts.
    #[arg(long)]
    count: usize,
    /// Targets already built that the new layouts must be told apart from (targets.toml or
    /// target.toml; default none: the new layouts only from each other).
    #[arg(long)]
    with: Vec<PathBuf>,
    /// The first seed tried; each layout takes the next seed that passes.
    #[arg(long, default_value_t = 1)]
    layout_seed: u64,
    /// The layouts' names, comma-separated (default T1, T2, … after the given targets).
    #[arg(long, value_delimiter = ',')]
    names: Vec<String>,
    /// The folder to write NAME.toml into (created if missing).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    grid: GridArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs a `targets` command.
pub fn run(c: TargetsCommand) -> anyhow::Result<()> {
    match c {
        TargetsCommand::Check(a) => check_cmd(a),
        TargetsCommand::Design(a) => design_cmd(a),
        TargetsCommand::Coverage(a) => coverage_cmd(a),
    }
}

fn coverage_cmd(a: CoverageArgs) -> anyhow::Result<()> {
    use agvloc_fusion::handover::{coverage, HandoverConfig};
    let set = files::load_targets(&a.targets)?;
    let placements = set.placements().map_err(|id| {
        anyhow::anyhow!(
            "{}: target {id} has no facing_deg (the hand-over needs every target's)",
            a.targets.display()
        )
    })?;
    let name = a.path.display().to_string();
    let path = files::parse_path_csv(&files::read(&a.path)?, &name)?;
    let [lo, hi] = super::args::number_pair(&a.range_m, &[','], "--range-m", "MIN,MAX")?;
    if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo < hi && hi <= 100.0) {
        bail!("--range-m {lo},{hi}: 0 < MIN < MAX ≤ 100 m");
    }
    if !(a.max_view_deg.is_finite() && a.max_view_deg > 0.0 && a.max_view_deg < 90.0) {
        bail!("--max-view-deg {}: between 0 and 90", a.max_view_deg);
    }
    if a.cameras.len() > agvloc_fusion::node::MAX_CAMERAS {
        bail!(
            "--camera-mm: at most {} cameras",
            agvloc_fusion::node::MAX_CAMERAS
        );
    }
    let config = HandoverConfig {
        range_m: (lo, hi),
        max_view_rad: a.max_view_deg.to_radians(),
        ..HandoverConfig::default()
    };
    let mut cameras = Vec::new();
    for c in &a.cameras {
        let [x, y] = super::args::number_pair(c, &[','], "--camera-mm", "X_MM,Y_MM")?;
        if !(x.is_finite() && y.is_finite() && x.abs() <= 20_000.0 && y.abs() <= 20_000.0) {
            bail!("--camera-mm {c}: within ±20 m of the control centre");
        }
        let rc = nalgebra::Vector2::new(x, y) * 1e-3;
        cameras.push((rc, coverage(&config, &placements, &path, &rc)));
    }
    let gaps: usize = cameras.iter().map(|(_, c)| c.gaps.len()).sum();
    let covered = |c: &agvloc_fusion::handover::Coverage| {
        if c.path_s > 0.0 {
            c.covered_s / c.path_s
        } else if c.gaps.is_empty() {
            1.0
        } else {
            0.0
        }
    };
    let id = |t: Option<u16>| t.map_or("-".to_string(), |t| t.to_string());
    if a.json {
        print_json(&json!({
            "targets": placements.len(),
            "path_s": cameras.first().map(|c| c.1.path_s),
            "cameras": cameras.iter().enumerate().map(|(k, (rc, c))| json!({
                "camera": k,
                "rotation_centre_mm": [rc[0] * 1e3, rc[1] * 1e3],
                "covered_fraction": covered(c),
                "gaps": c.gaps.iter().map(|g| json!({"from_s": g.0, "to_s": g.1})).collect::<Vec<_>>(),
                "handovers": c.handovers.iter().map(|h| json!({"t_s": h.t_s, "from_target": h.from, "to_target": h.to, "overlap_s": h.overlap_s})).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
            "passed": gaps == 0,
        }))?;
    } else {
        for (k, (rc, c)) in cameras.iter().enumerate() {
            outln!(
                "camera {k} ({:.0}, {:.0}) mm: a target in view {:.1} % of {:.1} s; hand-overs: {}",
                rc[0] * 1e3,
                rc[1] * 1e3,
                100.0 * covered(c),
                c.path_s,
                c.handovers
                    .iter()
                    .map(|h| format!("{:.2} s {}→{}", h.t_s, id(h.from), id(h.to)))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            for g in &c.gaps {
                outln!("  no target in view from {:.1} s to {:.1} s", g.0, g.1);
            }
        }
    }
    if gaps > 0 {
        return Err(anyhow::Error::new(super::ExitWith {
            code: 3,
            message: format!("stretches of the path without a target in view: {gaps}"),
            reported: a.json,
        }));
    }
    Ok(())
}

/// The targets of the files, with ids (a lone target.toml numbered by its place).
fn load_all(paths: &[PathBuf]) -> anyhow::Result<Vec<(u32, Target)>> {
    let mut all: Vec<(u32, Target)> = Vec::new();
    // Lone target.tomls (their places in `all`), numbered once the sets' ids are known.
    let mut lone: Vec<usize> = Vec::new();
    for p in paths {
        let text = files::read(p)?;
        let entries: Vec<(u32, Target)> = if files::is_target_set(&text) {
            // The text read once: parsed here, its `file` entries relative to `p`'s folder.
            files::parse_targets(&text, &p.display().to_string())?
                .iter()
                .map(|(id, t)| (id, t.clone()))
                .collect()
        } else {
            lone.push(all.len());
            vec![(0, files::parse_target(&text, &p.display().to_string())?)]
        };
        for (id, t) in entries {
            if let Some((_, o)) = all.iter().find(|(i, _)| id != 0 && *i == id) {
                bail!(
                    "{}: target id {id} ({}) is already taken by {}: give the targets distinct ids",
                    p.display(),
                    t.name,
                    o.name
                );
            }
            all.push((id, t));
        }
    }
    if all.len() > MAX_TARGETS {
        bail!("{} targets: at most {MAX_TARGETS}", all.len());
    }
    // A lone target.toml takes the lowest id no set uses, in the order given.
    for at in lone {
        let id = (1..)
            .find(|i| all.iter().all(|(j, _)| j != i))
            .unwrap_or(u32::MAX);
        all[at].0 = id;
    }
    Ok(all)
}

fn bar(total: usize, hidden: bool) -> indicatif::ProgressBar {
    super::progress_bar(total as u64, "{bar:40} {pos}/{len} blob sets {msg}", hidden)
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn confusion_line(c: &Confusion) -> String {
    format!(
        "  target {} seen from {:.1} m, {:+.0}° ({}), {} LEDs: matched as {} with {} LEDs, {:.2} px RMS, camera {:.0} mm off",
        c.seen,
        c.distance_m,
        c.bearing_deg,
        if c.front { "front" } else { "back" },
        c.leds_visible,
        c.matched_as,
        c.leds_matched,
        c.rms_px,
        c.camera_error_mm
    )
}

fn report_json(r: &CheckReport, targets: &[(u32, Target)]) -> serde_json::Value {
    json!({
        "passed": r.passed(),
        "targets": targets.iter().map(|(id, t)| json!({"id": id, "name": t.name, "leds": t.leds.len()})).collect::<Vec<_>>(),
        "blob_sets": r.trials,
        "empty_views": r.empty_views,
        "confusions": r.confusions,
        "self_confusions": r.self_confusions,
        "alone_matches": r.alone.len(),
        "alone_most_leds": r.alone.iter().map(|c| c.leds_matched).max(),
        "misses": r.misses.iter().zip(&r.misses_full).map(|((id, m), (_, f))| json!({"id": id, "blob_sets": m, "of_all_leds": f})).collect::<Vec<_>>(),
    })
}

fn check_cmd(a: CheckArgs) -> anyhow::Result<()> {
    let targets = load_all(&a.files)?;
    let (camera, grid) = a.grid.load()?;
    grid.validate_for(targets.len())
        .map_err(anyhow::Error::msg)?;
    let refs: Vec<(u32, &Target)> = targets.iter().map(|(i, t)| (*i, t)).collect();
    let total = refs.len() * grid.trials_per_target();
    let b = bar(total, a.json);
    let r = check_involving(
        &camera,
        &refs,
        &VisionConfig::default(),
        &grid,
        None,
        threads(),
        &|done, _| b.set_position(done as u64),
    );
    b.finish_and_clear();
    // Not told apart: exit 3 (bad input is 1), so that a script tells the two apart.
    let verdict = |reported: bool| {
        if r.passed() {
            Ok(())
        } else {
            Err(anyhow::Error::new(super::ExitWith {
                code: 3,
                message: format!(
                    "not told apart: {} confusions between targets, {} wrong matches of a target with itself",
                    r.confusions.len(),
                    r.self_confusions.len()
                ),
                reported,
            }))
        }
    };
    if a.json {
        print_json(&report_json(&r, &targets))?;
        return verdict(true);
    }
    outln!(
        "{} targets, {} blob sets (each against every target): {}",
        targets.len(),
        r.trials,
        if r.passed() {
            "told apart"
        } else {
            "NOT told apart"
        }
    );
    for c in r.confusions.iter().take(20) {
        outln!("{}", confusion_line(c));
    }
    for c in r.self_confusions.iter().take(20) {
        outln!("{} (a wrong LED)", confusion_line(c));
    }
    if let Some(c) = r.alone.iter().max_by_key(|c| c.leds_matched) {
        outln!(
            "  {} blob sets also matched another target tried alone (the vision chose right; at most {} LEDs)",
            r.alone.len(),
            c.leds_matched
        );
    }
    for ((id, m), (_, f)) in r.misses.iter().zip(&r.misses_full) {
        if *m > 0 {
            outln!(
                "  target {id} not found in {m} blob sets ({f} of them with all its LEDs in view)"
            );
        }
    }
    verdict(false)
}

fn design_cmd(a: DesignArgs) -> anyhow::Result<()> {
    if !(1..=MAX_TARGETS).contains(&a.count) {
        bail!("--count {}: 1 to {MAX_TARGETS}", a.count);
    }
    let (camera, grid) = a.grid.load()?;
    let mut set: Vec<(u32, Target)> = load_all(&a.with)?;
    if set.len() + a.count > MAX_TARGETS {
        bail!(
            "{} targets and {} more: at most {MAX_TARGETS}",
            set.len(),
            a.count
        );
    }
    let names: Vec<String> = if a.names.is_empty() {
        (0..a.count)
            .map(|k| format!("T{}", set.len() + k + 1))
            .collect()
    } else if a.names.len() == a.count {
        a.names.clone()
    } else {
        bail!(
            "--names gives {} names for --count {}",
            a.names.len(),
            a.count
        );
    };
    if let Some(n) = names
        .iter()
        .enumerate()
        .find_map(|(k, n)| names[..k].contains(n).then_some(n))
    {
        bail!("--names gives {n:?} twice");
    }
    if let Some(n) = names
        .iter()
        .find(|n| set.iter().any(|(_, t)| &t.name == *n))
    {
        bail!("--names: {n:?} is the name of a --with target");
    }
    grid.validate_for(set.len() + a.count)
        .map_err(anyhow::Error::msg)?;
    if let Some(n) = names.iter().find(|n| {
        n.is_empty()
            || !n
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    }) {
        bail!("--names: {n:?} is not a file name of letters, digits, - and _");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let config = VisionConfig::default();
    let b = bar(0, a.json);
    let mut seed = a.layout_seed;
    let mut written = Vec::new();
    for name in &names {
        let mut tried = 0u32;
        let first = seed;
        let target = loop {
            tried += 1;
            if tried > 200 {
                bail!(
                    "{name}: no layout passed in the 200 seeds from {first}: the grid may be too strict"
                );
            }
            let t = irregular(name, seed, nalgebra::Vector3::zeros());
            seed = seed.wrapping_add(1);
            let id = (1..=u32::from(u16::MAX))
                .find(|i| set.iter().all(|(j, _)| j != i))
                .context("no target id left (1 to 65535)")?;
            let mut with: Vec<(u32, &Target)> = set.iter().map(|(i, t)| (*i, t)).collect();
            with.push((id, &t));
            let total = with.len() * grid.trials_per_target();
            b.set_length(total as u64);
            b.set_position(0);
            b.set_message(format!("{name}, seed {}", seed.wrapping_sub(1)));
            let r = check_involving(
                &camera,
                &with,
                &config,
                &grid,
                Some(with.len() - 1),
                threads(),
                &|done, _| b.set_position(done as u64),
            );
            if r.passed() {
                break (id, t, seed.wrapping_sub(1));
            }
        };
        let (id, t, s) = target;
        let path = a.out.join(format!("{name}.toml"));
        super::calibrate::write_checked(&path, &files::target_toml(&t), files::parse_target)?;
        written.push(
            json!({"name": name, "id": id, "layout_seed": s, "file": path.display().to_string()}),
        );
        set.push((id, t));
    }
    b.finish_and_clear();
    if a.json {
        return print_json(&json!({"layouts": written}));
    }
    for w in &written {
        outln!(
            "{}: layout seed {}, told apart from the others: {}",
            w["name"].as_str().unwrap_or_default(),
            w["layout_seed"],
            w["file"].as_str().unwrap_or_default()
        );
    }
    Ok(())
}
