//! `agvloc export --foxglove IN.mcap OUT.mcap`: a recording (the black box, `agvloc record`,
//! `agvloc sim --record` with its ground truth) converted to the channels of the live view, so
//! that Foxglove opens it. The input is only read; the output is written to `OUT.partial` and
//! renamed when whole, so a reader never sees half a file.

use crate::scene::{Scene, SceneConfig, SceneStats};
use crate::ViewError;
use agvloc_record::{Damage, ReadEnd, Reader};
use foxglove::Context;
use std::io::Write;
use std::path::Path;

/// What an export read and wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    /// The recording.
    pub input: String,
    /// The Foxglove file.
    pub output: String,
    /// Messages read from the recording.
    pub messages_read: u64,
    /// How the recording ended: `complete` or `truncated` (cut short: all of it up to the last
    /// whole chunk was exported).
    pub input_end: &'static str,
    /// Damage the reader skipped in the recording.
    pub input_damage: Damage,
    /// Log-time span of the recording, s.
    pub span_s: f64,
    /// What the view made of it.
    pub scene: SceneStats,
    /// Bytes written.
    pub output_bytes: u64,
}

/// Exports `input` to `output`; `progress(bytes_read)` is called as it goes.
pub fn export(
    input: &Path,
    output: &Path,
    config: SceneConfig,
    mut progress: impl FnMut(u64),
) -> Result<ExportSummary, ViewError> {
    config.check().map_err(ViewError::Config)?;
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize()) {
        if a == b {
            return Err(ViewError::Config(format!(
                "{}: the output would overwrite the recording",
                output.display()
            )));
        }
    }
    let mut name = output.as_os_str().to_owned();
    name.push(".partial");
    let tmp = std::path::PathBuf::from(name);
    // The temporary file is removed before it is written: it must not be the recording (a
    // `sim --record` killed half-way leaves exactly `run.mcap.partial`).
    if let (Ok(a), Ok(b)) = (input.canonicalize(), tmp.canonicalize()) {
        if a == b {
            return Err(ViewError::Config(format!(
                "{}: the export's temporary file would be the recording; choose another output",
                tmp.display()
            )));
        }
    }
    let reader = Reader::open(input)?;
    let io = |p: &Path, source: std::io::Error| ViewError::Io {
        path: p.display().to_string(),
        source,
    };
    match std::fs::remove_file(&tmp) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(&tmp, e)),
    }
    let ctx = Context::new();
    let options = foxglove::McapWriteOptions::default()
        .profile("")
        .compression(Some(foxglove::McapCompression::Zstd));
    let writer = ctx
        .mcap_writer_with_options(options)
        .create_new_buffered_file(&tmp)
        .map_err(|e| ViewError::foxglove(format!("cannot write {}", tmp.display()), e))?;
    let result = convert(reader, &ctx, config, &mut progress);
    // The file is finished whatever happened, and removed unless the export succeeded.
    let closed = writer.close();
    let (reader, scene, read, first, last) = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let finished = closed
        .map_err(|e| ViewError::foxglove(format!("cannot finish {}", tmp.display()), e))
        .and_then(|mut file| {
            file.flush().map_err(|e| io(&tmp, e))?;
            file.get_ref().sync_all().map_err(|e| io(&tmp, e))
        })
        .and_then(|()| verify(&tmp))
        .and_then(|()| std::fs::rename(&tmp, output).map_err(|e| io(output, e)));
    if let Err(e) = finished {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // The rename itself on disk.
    if let Some(dir) = output.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    let output_bytes = std::fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    let input_end = match reader.end() {
        ReadEnd::Complete => "complete",
        _ => "truncated",
    };
    let damage = reader.damage();
    Ok(ExportSummary {
        input: input.display().to_string(),
        output: output.display().to_string(),
        messages_read: read,
        input_end,
        input_damage: damage,
        span_s: last.saturating_sub(first) as f64 / 1e9,
        scene,
        output_bytes,
    })
}

/// The written file read back whole: the Foxglove SDK only logs a write error (a full disk),
/// so a file is renamed into place only when it reads as complete and undamaged.
fn verify(path: &Path) -> Result<(), ViewError> {
    let mut reader = Reader::open(path)?;
    for m in reader.by_ref() {
        m?;
    }
    if *reader.end() != ReadEnd::Complete || reader.damage().any() {
        return Err(ViewError::Io {
            path: path.display().to_string(),
            source: std::io::Error::other(format!(
                "the written file does not read back whole ({:?}, {:?}): is the disk full?",
                reader.end(),
                reader.damage()
            )),
        });
    }
    Ok(())
}

type Converted = (Reader, SceneStats, u64, u64, u64);

fn convert(
    mut reader: Reader,
    ctx: &std::sync::Arc<Context>,
    config: SceneConfig,
    progress: &mut impl FnMut(u64),
) -> Result<Converted, ViewError> {
    let mut scene = Scene::new(ctx, config, 0)?;
    let (mut read, mut first, mut last) = (0u64, u64::MAX, 0u64);
    // Not a `for` loop: the body asks the reader how far it got.
    #[allow(clippy::while_let_on_iterator)]
    while let Some(m) = reader.next() {
        let m = m?;
        read += 1;
        first = first.min(m.log_time_ns);
        last = last.max(m.log_time_ns);
        scene.wire(&m.channel.topic, &m.data, m.log_time_ns);
        scene.tick(m.log_time_ns);
        if read % 1000 == 0 {
            progress(reader.bytes_read());
        }
    }
    scene.finish(last);
    let stats = scene.stats();
    if read == 0 {
        first = 0;
    }
    Ok((reader, stats, read, first, last))
}
