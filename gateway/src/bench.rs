//! `agvloc bench gateway`: request → response latency of register map v1 as a PLC sees it, and
//! the age of the pose it gets, alone and with 100 idle and 10 aggressive clients attached.
//! Everything runs on this machine over loopback: a poses source publishing `fusion/pose` on a
//! private bus domain, the real bridge and server, and plain TCP clients.

use crate::config::GatewayConfig;
use crate::map::POSE_BLOCK_LEN;
use crate::server::{serve, Shared};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{FusionPose, STATE_TRACKING};
use agvloc_bus::topic::FusionPoseTopic;
use agvloc_bus::{ipc, Bus};
use std::collections::HashMap;
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Percentiles of a set of durations, µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Largest.
    pub max_us: f64,
    /// Samples.
    pub n: usize,
}

impl Percentiles {
    fn of(mut v: Vec<f64>) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Self {
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us: at(1.0),
            n: v.len(),
        }
    }
}

/// One scenario's figures.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Scenario {
    /// Request sent → whole response received, by the 10 Hz poller.
    pub latency: Percentiles,
    /// `fusion/pose` published → response received, for the pose the response carried.
    pub pose_age: Percentiles,
    /// Requests per second the aggressive clients got answered (0 when there are none).
    pub aggressive_answered_per_s: f64,
    /// Of those, answered "server device busy" (the rate limit).
    pub aggressive_busy_per_s: f64,
}

/// The benchmark's report.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Report {
    /// One 10 Hz poller alone.
    pub alone: Scenario,
    /// The poller with 100 idle connections and 10 clients requesting as fast as they can.
    pub loaded: Scenario,
}

/// One read of 0–23 from unit 1: the registers, or `None` for an exception.
fn read_block(s: &mut TcpStream, tid: u16) -> std::io::Result<Option<Vec<u16>>> {
    Ok(crate::client::read_holding(s, tid, 1, 0, POSE_BLOCK_LEN)?.ok())
}

/// Runs both scenarios, `requests` polls each at `poll_hz`.
pub fn run(requests: u32, poll_hz: f64) -> std::io::Result<Report> {
    let domain = format!("benchgw{}", std::process::id());
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let stop = Arc::new(AtomicBool::new(false));
    let published: Arc<Mutex<HashMap<u32, u64>>> = Arc::new(Mutex::new(HashMap::new()));
    let to_io = |e: agvloc_bus::BusError| std::io::Error::other(e.to_string());

    // The source: fusion/pose at 60 Hz, each pose's event time its publish time.
    let source = {
        let (stop, published, domain, clock) = (
            stop.clone(),
            published.clone(),
            domain.clone(),
            clock.clone(),
        );
        std::thread::spawn(move || -> Result<(), agvloc_bus::BusError> {
            let bus = Bus::<ipc::Service>::open(&domain, "bench-source", clock.clone())?;
            let mut p = bus.publisher::<FusionPoseTopic>()?;
            let mut k = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let now = clock.now_ns();
                let pose = FusionPose {
                    x_m: k as f64 * 1e-3,
                    covariance: [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-8],
                    state: STATE_TRACKING,
                    ..Default::default()
                };
                p.publish(now, &pose)?;
                if let Ok(mut m) = published.lock() {
                    m.insert((now / 1_000_000) as u32, now);
                }
                k += 1;
                std::thread::sleep(Duration::from_micros(16_667));
            }
            Ok(())
        })
    };
    // The gateway: the real bridge and server.
    let shared = Arc::new(Shared::default());
    let config = Arc::new(GatewayConfig {
        bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        max_clients: 200,
        ..GatewayConfig::default()
    });
    let bridge = {
        let (stop, shared, domain, clock) =
            (stop.clone(), shared.clone(), domain.clone(), clock.clone());
        std::thread::spawn(move || -> Result<(), agvloc_bus::BusError> {
            let bus = Bus::<ipc::Service>::open(&domain, "bench-gateway", clock)?;
            crate::bridge::run(
                &bus,
                &shared,
                &|| stop.load(Ordering::Relaxed),
                Duration::from_micros(200),
            )
        })
    };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let listener = runtime.block_on(tokio::net::TcpListener::bind(config.bind))?;
    let addr = listener.local_addr()?;
    let server = {
        let (stop, shared, config) = (stop.clone(), shared.clone(), config.clone());
        std::thread::spawn(move || {
            runtime.block_on(serve(listener, config, shared, async move {
                while !stop.load(Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            }))
        })
    };
    // Wait for the first pose to reach the gateway.
    for _ in 0..5000 {
        if shared
            .state
            .lock()
            .map(|s| s.pose.is_some())
            .unwrap_or(false)
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let poll = |n: u32| -> std::io::Result<Scenario> {
        let mut s = TcpStream::connect(addr)?;
        s.set_nodelay(true)?;
        let (mut lat, mut age) = (Vec::new(), Vec::new());
        for k in 0..n {
            let t0 = clock.now_ns();
            let regs = read_block(&mut s, k as u16)?;
            let t1 = clock.now_ns();
            lat.push((t1 - t0) as f64 * 1e-3);
            if let Some(r) = regs {
                let ms = (u32::from(r[10]) << 16) | u32::from(r[11]);
                if let Some(t_pub) = published.lock().ok().and_then(|m| m.get(&ms).copied()) {
                    age.push(t1.saturating_sub(t_pub) as f64 * 1e-3);
                }
            }
            std::thread::sleep(Duration::from_secs_f64(1.0 / poll_hz));
        }
        Ok(Scenario {
            latency: Percentiles::of(lat),
            pose_age: Percentiles::of(age),
            ..Default::default()
        })
    };
    let alone = poll(requests)?;
    // 100 idle connections, 10 aggressive ones.
    let idle: Vec<TcpStream> = (0..100)
        .filter_map(|_| TcpStream::connect(addr).ok())
        .collect();
    let load_stop = Arc::new(AtomicBool::new(false));
    let (answered, busy) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let aggressive: Vec<_> = (0..10)
        .map(|_| {
            let (load_stop, answered, busy) = (load_stop.clone(), answered.clone(), busy.clone());
            std::thread::spawn(move || -> std::io::Result<()> {
                let mut s = TcpStream::connect(addr)?;
                s.set_nodelay(true)?;
                let mut tid = 0u16;
                while !load_stop.load(Ordering::Relaxed) {
                    tid = tid.wrapping_add(1);
                    match read_block(&mut s, tid)? {
                        Some(_) => answered.fetch_add(1, Ordering::Relaxed),
                        None => busy.fetch_add(1, Ordering::Relaxed),
                    };
                }
                Ok(())
            })
        })
        .collect();
    let t0 = clock.now_ns();
    let mut loaded = poll(requests)?;
    let span_s = (clock.now_ns() - t0) as f64 * 1e-9;
    load_stop.store(true, Ordering::Relaxed);
    for a in aggressive {
        let _ = a.join();
    }
    drop(idle);
    let busy_n = busy.load(Ordering::Relaxed) as f64;
    loaded.aggressive_answered_per_s = (answered.load(Ordering::Relaxed) as f64 + busy_n) / span_s;
    loaded.aggressive_busy_per_s = busy_n / span_s;
    stop.store(true, Ordering::Relaxed);
    let _ = server.join();
    let _ = bridge.join().map(|r| r.map_err(to_io));
    let _ = source.join().map(|r| r.map_err(to_io));
    Ok(Report { alone, loaded })
}
