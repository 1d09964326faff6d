//! Any request into the gateway's request path (`agvloc_gateway::server::answer`), with writes
//! enabled and disabled, and any bytes through its MBAP frame guard: a response or an
//! exception, never a panic, and never a write accepted where the map forbids it.
#![no_main]

use agvloc_gateway::map::{COMMAND_START, RESULT_REGISTER};
use agvloc_gateway::server::{answer, MbapGuard};
use agvloc_gateway::{GatewayConfig, Shared};
use libfuzzer_sys::fuzz_target;
use std::borrow::Cow;
use std::sync::Arc;
use tokio_modbus::prelude::{Request, Response};

fuzz_target!(|data: &[u8]| {
    let _ = MbapGuard::default().feed(data);
    if data.len() < 6 {
        return;
    }
    let word = |i: usize| u16::from_be_bytes([data[i % data.len()], data[(i + 1) % data.len()]]);
    let (unit, fc, addr, n) = (data[0], data[1], word(2), word(4));
    let values: Vec<u16> = (0..usize::from(n % 200)).map(|k| word(6 + 2 * k)).collect();
    let request = match fc % 8 {
        0 => Request::ReadHoldingRegisters(addr, n),
        1 => Request::ReadInputRegisters(addr, n),
        2 => Request::WriteSingleRegister(addr, n),
        3 => Request::WriteMultipleRegisters(addr, Cow::Owned(values)),
        4 => Request::ReadCoils(addr, n),
        5 => Request::MaskWriteRegister(addr, n, n),
        6 => Request::ReadWriteMultipleRegisters(addr, n, addr, Cow::Owned(values)),
        _ => Request::ReadDiscreteInputs(addr, n),
    };
    let peer: std::net::SocketAddr = "127.0.0.1:5000".parse().unwrap();
    for writes in [false, true] {
        let config = Arc::new(GatewayConfig {
            writes_enabled: writes,
            write_allow: vec![peer.ip()],
            ..GatewayConfig::default()
        });
        let shared = Arc::new(Shared::default());
        match answer(&shared, &config, peer, unit, request.clone()) {
            Ok(Response::ReadHoldingRegisters(r)) | Ok(Response::ReadInputRegisters(r)) => {
                assert_eq!(r.len(), usize::from(n));
            }
            Ok(Response::WriteSingleRegister(a, _)) | Ok(Response::WriteMultipleRegisters(a, _)) => {
                assert!(writes && a >= COMMAND_START && a < RESULT_REGISTER);
            }
            Ok(other) => panic!("a response the map does not have: {other:?}"),
            Err(_) => {}
        }
    }
});
