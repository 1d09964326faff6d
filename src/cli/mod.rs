//! The subcommands: thin adapters from the command line to the libraries.

/// `println!` that returns an error instead of panicking when stdout is closed (`agvloc bus
/// echo … | head -1`); `main` ends such a command quietly.
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($t)*).map_err(anyhow::Error::from)?
    }};
}

/// `print!` that returns an error instead of panicking when stdout is closed.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout(), $($t)*).map_err(anyhow::Error::from)?
    }};
}

pub mod args;
pub mod bench;
pub mod bus;
pub mod calibrate;
pub mod camera;
pub mod devices;
pub mod fusion;
pub mod gateway;
#[cfg(feature = "sim")]
pub mod mock;
pub mod plc;
pub mod plot;
pub mod record;
pub mod run;
#[cfg(feature = "sim")]
pub mod sim;
#[cfg(feature = "sim")]
pub mod simlive;
#[cfg(feature = "sim")]
pub mod simplot;
#[cfg(feature = "sim")]
pub mod simrecord;
pub mod status;
pub mod targets;
pub mod view;
pub mod vision;
pub mod visionnode;

use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::{ipc, Bus};
use std::sync::Arc;

/// Options every command takes.
#[derive(Debug, clap::Args)]
pub struct Global {
    /// Bus domain: processes see each other only within one domain.
    #[arg(
        long,
        global = true,
        env = "AGVLOC_BUS_DOMAIN",
        default_value = PRODUCTION_DOMAIN
    )]
    pub domain: String,
    /// More log output on stderr (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
}

/// The production bus domain: the default of every node.
pub const PRODUCTION_DOMAIN: &str = "agvloc";
/// The bus domain simulated sources publish into unless told otherwise.
#[cfg(feature = "sim")]
pub const SIMULATION_DOMAIN: &str = "agvloc-sim";

/// Whether the bus domain was given (`--domain` or `AGVLOC_BUS_DOMAIN`) rather than defaulted.
pub fn domain_given() -> bool {
    std::env::var_os("AGVLOC_BUS_DOMAIN").is_some()
        || std::env::args_os().any(|a| {
            let a = a.to_string_lossy();
            a == "--domain" || a.starts_with("--domain=")
        })
}

/// The domain a simulated source publishes into: the simulation's by default; a given domain
/// as given, except the production domain, which takes `into_production`.
#[cfg(feature = "sim")]
pub fn simulation_domain(global: &Global, into_production: bool) -> anyhow::Result<String> {
    if !domain_given() {
        return Ok(SIMULATION_DOMAIN.to_owned());
    }
    if global.domain == PRODUCTION_DOMAIN && !into_production {
        anyhow::bail!(
            "a simulated source would publish into the production bus domain `{PRODUCTION_DOMAIN}`, \
             where a deployed system reads its devices; give --into-production if that is meant"
        );
    }
    Ok(global.domain.clone())
}

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Installs the Ctrl-C / SIGTERM handler: long-running commands then finish what they were
/// doing (close the recording, print their summary) and exit.
pub fn install_stop_handler() {
    // If a handler cannot be installed the process still stops on signals, only less tidily.
    let _ = ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::SeqCst));
}

/// Whether the process was asked to stop.
pub fn stop_requested() -> bool {
    STOP.load(std::sync::atomic::Ordering::SeqCst)
}

/// Logs go to stderr, so that `--json` output on stdout stays clean.
pub fn init_logging(verbose: u8, on_bus: bool) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colours only for a person at a terminal, never escape codes in a log file or the journal.
    use std::io::IsTerminal;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let journal = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        // A closed stderr must not end the program: tracing's own complaint about it would
        // go to that same stderr, through a panicking `eprintln!`.
        .log_internal_errors(false)
        .with_filter(filter);
    // `agvloc run`: the nodes' lines of level info and above also go on the bus (`log`),
    // whatever the journal's level (docs/deployment.md "Logs").
    let bus = on_bus.then(|| {
        agvloc_runtime::buslog::BusLogLayer::new(
            &agvloc_runtime::buslog::LOG_SINK,
            Arc::new(MonotonicClock),
        )
        .with_filter(tracing_subscriber::filter::LevelFilter::INFO)
    });
    tracing_subscriber::registry()
        .with(journal)
        .with(bus)
        .init();
    // iceoryx2 logs through its own logger: keep it quiet unless asked.
    agvloc_bus::set_iceoryx2_log_level(match verbose {
        0 | 1 => agvloc_bus::LogLevel::Error,
        _ => agvloc_bus::LogLevel::Info,
    });
}

/// Joins the live bus (between processes) as node `name`, on the host's monotonic clock.
pub fn live_bus(global: &Global, name: &str) -> anyhow::Result<Bus<ipc::Service>> {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    Ok(Bus::open(&global.domain, name, clock)?)
}

/// A progress bar over `size` bytes (of a file being read), hidden when `hidden` (`--json`:
/// stdout and stderr stay the program's).
pub fn bytes_bar(size: u64, hidden: bool) -> indicatif::ProgressBar {
    progress_bar(size, "{bar:40} {bytes}/{total_bytes} {msg}", hidden)
}

/// A progress bar over `len` steps drawn with indicatif's `template`, hidden when `hidden`.
pub fn progress_bar(len: u64, template: &str, hidden: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    if hidden {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar
}

/// `v` rounded to `decimals` decimals as a JSON number, so that the same run prints the same
/// bytes; null if it is not finite.
pub fn rounded_json(v: f64, decimals: i32) -> serde_json::Value {
    let d = 10f64.powi(decimals);
    if v.is_finite() {
        serde_json::json!((v * d).round() / d)
    } else {
        serde_json::Value::Null
    }
}

/// The fusion's estimate of the relation between its two camera chains as JSON (`agvloc
/// fusion --json`, `agvloc sim --json`): the back chain's fixed offset minus the front one's
/// in the AGV's frame, each chain's (front, back) range scale and bearing, their σ, and the
/// pairs of frames it was learnt from. Null without one.
pub fn chain_relation_json(
    e: Option<agvloc_fusion::relation::RelationEstimate>,
) -> serde_json::Value {
    let Some(e) = e else {
        return serde_json::Value::Null;
    };
    // Rounded to a thousandth of the unit (µm, ppm, µrad) and a microdegree.
    let round = |v: f64, k: f64, decimals: i32| rounded_json(v * k, decimals);
    let r = |v: f64, k: f64| round(v, k, 3);
    let deg = 180.0 / std::f64::consts::PI;
    serde_json::json!({
        "back_minus_front_mm": [r(e.d[0], 1e3), r(e.d[1], 1e3)],
        "back_minus_front_yaw_deg": round(e.d[2], deg, 6),
        "sd_mm": [r(e.sd[0], 1e3), r(e.sd[1], 1e3)],
        "sd_yaw_deg": round(e.sd[2], deg, 6),
        "range_scale_ppm": [r(e.range_scale[0].0, 1e6), r(e.range_scale[1].0, 1e6)],
        "range_scale_sd_ppm": [r(e.range_scale[0].1, 1e6), r(e.range_scale[1].1, 1e6)],
        "bearing_urad": [r(e.bearing_rad[0].0, 1e6), r(e.bearing_rad[1].0, 1e6)],
        "bearing_sd_urad": [r(e.bearing_rad[0].1, 1e6), r(e.bearing_rad[1].1, 1e6)],
        "pairs": e.pairs,
        "rejected_pairs": e.rejected,
    })
}

/// Prints one JSON object on stdout.
pub fn print_json(value: &serde_json::Value) -> anyhow::Result<()> {
    outln!("{}", serde_json::to_string(value)?);
    Ok(())
}

/// Whether an error comes from stdout being closed (the reader of a pipe went away): not a
/// failure of the command, which then ends quietly.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// An error that ends the program with its own exit code (any other error is 1): `agvloc
/// targets check` ends with 3 when the targets are not told apart. `reported`: its `--json`
/// form is printed already (inside the command's result).
#[derive(Debug)]
pub struct ExitWith {
    /// The exit code.
    pub code: u8,
    /// What went wrong.
    pub message: String,
    /// Whether `--json` output was printed already.
    pub reported: bool,
}

impl std::fmt::Display for ExitWith {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for ExitWith {}

/// An error whose `--json` form the command has already printed (inside its own result
/// object): the caller reports it on stderr only, so that stdout stays one object.
#[derive(Debug)]
pub struct Reported(pub String);

impl std::fmt::Display for Reported {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Reported {}

/// The `--json` form of an error: one object `{"error": {"message", "causes"}}`.
pub fn error_json(e: &anyhow::Error) -> serde_json::Value {
    serde_json::json!({"error": {
        "message": format!("{e:#}"),
        "causes": e.chain().map(|c| c.to_string()).collect::<Vec<_>>(),
    }})
}
