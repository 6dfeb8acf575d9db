//! The RSU loop on a std host over a TCP socket, with simulated vehicles on the other end.
//!
//! `cargo run -p rsu-runtime --features std --example rsu_tcp [-- SECONDS [KEY_FILE|- [STATE_FILE]]]`
//!
//! The RSU side is exactly the firmware's: `Rsu::run` over an embedded-io link, an embedded-hal delay and a
//! clock. The vehicle side drives a handful of cars along the paper map's paths, reports every 100 ms as
//! authenticated COBS-framed postcard frames (each car holds only its own derived key), checks each
//! advisory's tag, follows acceleration advisories and keeps its speed on "use local planning".
//!
//! Keys: `KEY_FILE` holds 64 bytes (master key, operator key; `head -c 64 /dev/urandom > rsu.keys`); without
//! it (or with `-`) a fresh random key set is made for the run. No key is in the source.
//!
//! Replay state: with `STATE_FILE` the operator's and the advisories' sequence numbers are kept there
//! ([`FileStore`]) and a rerun continues them; without it they live in memory only.

use std::io::{Read as _, Write as _};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use rsu_runtime::auth::{Key, KeySet};
use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::map::{IntersectionMap, paper_paths};
use rsu_runtime::message::{
    AdvisoryKind, Frame, FrameAccumulator, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport,
    encode_cobs_frame,
};
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use rsu_runtime::rsu::{Clock, Rsu, RsuConfig};
use rsu_runtime::state::FileStore;

/// A TCP stream as an embedded-io link.
struct TcpLink(TcpStream);

impl embedded_io::ErrorType for TcpLink {
    type Error = std::io::Error;
}

impl embedded_io::Read for TcpLink {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, Self::Error> {
        self.0.read(buf)
    }
}

impl embedded_io::ReadReady for TcpLink {
    fn read_ready(&mut self) -> Result<bool, Self::Error> {
        self.0.set_nonblocking(true)?;
        let mut probe = [0u8; 1];
        let ready = match self.0.peek(&mut probe) {
            Ok(n) => Ok(n > 0),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(false),
            Err(e) => Err(e),
        };
        self.0.set_nonblocking(false)?;
        ready
    }
}

impl embedded_io::Write for TcpLink {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
        self.0.write(buf)
    }
    fn flush(&mut self) -> Result<(), Self::Error> {
        self.0.flush()
    }
}

struct StdDelay;
impl embedded_hal::delay::DelayNs for StdDelay {
    fn delay_ns(&mut self, ns: u32) {
        std::thread::sleep(Duration::from_nanos(ns as u64));
    }
}

struct StdClock(Instant);
impl Clock for StdClock {
    fn now_ms(&mut self) -> u64 {
        self.0.elapsed().as_millis() as u64
    }
}

struct Car {
    id: u32,
    path: u8,
    s_m: f32,
    speed_mps: f32,
    accel_mps2: f32,
    powertrain: Powertrain,
    key: Key,
    sequence: u64,
}

/// The vehicles' side: report, read advice, move.
fn vehicles(mut stream: TcpStream, ticks: u64, keys: KeySet, start: Instant) -> std::io::Result<(u64, u64)> {
    let paths = paper_paths();
    let mut cars: Vec<Car> = (0..8u32)
        .map(|i| Car {
            id: i + 1,
            path: (i * 5 % 12) as u8,
            s_m: 40.0 + 7.0 * i as f32,
            speed_mps: 10.0,
            accel_mps2: 0.0,
            powertrain: if i.is_multiple_of(2) { Powertrain::Petrol } else { Powertrain::Electric },
            key: keys.vehicle_key(i + 1),
            sequence: 0,
        })
        .collect();
    stream.set_read_timeout(Some(Duration::from_millis(20)))?;
    let mut accumulator = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
    let (mut advised, mut local) = (0u64, 0u64);
    for tick in 0..ticks {
        for car in &mut cars {
            let (xy, heading) = paths[car.path as usize].pose_at(car.s_m);
            let report = VehicleReport {
                vehicle_id: car.id,
                timestamp_ms: start.elapsed().as_millis() as u64,
                path: car.path,
                position_m: car.s_m,
                x_m: xy[0],
                y_m: xy[1],
                heading_rad: heading,
                speed_mps: car.speed_mps,
                accel_mps2: car.accel_mps2,
                powertrain: car.powertrain,
            };
            let mut buf = [0u8; MAX_COBS_FRAME_LEN];
            car.sequence += 1;
            let frame = Frame::new(Sender::Vehicle(car.id), car.sequence, Message::Report(report));
            if let Ok(frame) = encode_cobs_frame(&frame, Some(&car.key), &mut buf) {
                stream.write_all(frame)?;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
        let mut buf = [0u8; 4096];
        while let Ok(n) = stream.read(&mut buf) {
            if n == 0 {
                break;
            }
            accumulator.feed(&buf[..n], |m| {
                // A car follows only advice tagged with its own key.
                if let Ok(d) = m
                    && let Message::Advisory(a) = d.frame.message
                    && let Some(car) = cars.iter_mut().find(|c| c.id == a.vehicle_id)
                    && d.verify(&car.key)
                {
                    match a.kind {
                        AdvisoryKind::Accelerate { accel_mps2, .. } => {
                            car.accel_mps2 = accel_mps2;
                            advised += 1;
                        }
                        AdvisoryKind::UseLocalPlanning(_) => {
                            car.accel_mps2 = 0.0;
                            local += 1;
                        }
                    }
                }
            });
        }
        for car in &mut cars {
            let next = (car.speed_mps + car.accel_mps2 * 0.1).clamp(0.0, 16.0);
            car.s_m += 0.5 * (car.speed_mps + next) * 0.1;
            car.speed_mps = next;
        }
        // Cars that left the map re-enter at the start of their path.
        for car in &mut cars {
            if car.s_m > map_length(&paths[car.path as usize]) {
                car.s_m = 0.0;
            }
        }
        if tick % 10 == 9 {
            let shown: Vec<String> =
                cars.iter().take(3).map(|c| format!("car {} s={:.1} v={:.1}", c.id, c.s_m, c.speed_mps)).collect();
            println!("t={:>4.1}s  {}", (tick + 1) as f32 / 10.0, shown.join("  "));
        }
    }
    Ok((advised, local))
}

fn main() -> std::io::Result<()> {
    let seconds: u64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let keys = match std::env::args().nth(2).filter(|a| a != "-") {
        Some(path) => {
            let bytes =
                std::fs::read(&path).map_err(|e| std::io::Error::new(e.kind(), format!("key file {path}: {e}")))?;
            KeySet::from_bytes(&bytes)
                .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("key file {path}: {e}")))?
        }
        None => KeySet::derive(&random_secret()),
    };
    let ticks = seconds * 10;
    // One time base for cars and RSU, as GNSS time gives them in the field (reports are checked for freshness).
    let start = Instant::now();
    let car_keys = keys.clone();
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let address = listener.local_addr()?;
    println!("RSU listening on {address}, running {ticks} ticks");
    let client = std::thread::spawn(move || vehicles(TcpStream::connect(address)?, ticks, car_keys, start));
    let (stream, _) = listener.accept()?;
    stream.set_nodelay(true)?;
    let map = IntersectionMap::paper();
    let actor = NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view());
    let presets = [0.2, 0.5, 0.8];
    let mut link = TcpLink(stream);
    let stats = match std::env::args().nth(3) {
        Some(path) => {
            let store = FileStore::new(path);
            let mut rsu: Box<Rsu<'_, _, N_MAX, E_MAX, 64, FileStore>> =
                Box::new(Rsu::with_store(&map, actor, RsuConfig::default(), &presets, keys, store.clone())?);
            println!("replay state in {}: {:?}", store.path().display(), rsu.persistent_state());
            rsu.run(&mut link, &mut StdDelay, &mut StdClock(start), Some(ticks))
                .map_err(|rsu_runtime::rsu::RsuError::Link(e)| e)?;
            rsu.stats()
        }
        None => {
            let mut rsu: Box<Rsu<'_, _, N_MAX, E_MAX, 64>> =
                Box::new(Rsu::new(&map, actor, RsuConfig::default(), &presets, keys));
            rsu.run(&mut link, &mut StdDelay, &mut StdClock(start), Some(ticks))
                .map_err(|rsu_runtime::rsu::RsuError::Link(e)| e)?;
            rsu.stats()
        }
    };
    let (advised, local) = client.join().map_err(|_| std::io::Error::other("vehicle thread panicked"))??;
    println!(
        "RSU: {} ticks, {} reports, {} advisories, {} local-planning, {} frames refused as unauthenticated, \
         tampered, wrong-key or replayed; vehicles received {advised} advisories, {local} local-planning",
        stats.ticks,
        stats.reports,
        stats.advised,
        stats.local_planning,
        stats.rejected_unauthenticated + stats.rejected_tampered + stats.rejected_wrong_key + stats.rejected_replayed
    );
    Ok(())
}

/// 32 bytes from the standard library's per-process random hasher keys (seeded by the OS): enough for a
/// demo's key set without a `rand` dependency.
fn random_secret() -> [u8; 32] {
    use std::hash::{BuildHasher, Hasher};
    let mut secret = [0u8; 32];
    for (i, chunk) in secret.chunks_mut(8).enumerate() {
        let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
        hasher.write_usize(i);
        chunk.copy_from_slice(&hasher.finish().to_le_bytes());
    }
    secret
}

fn map_length(path: &rsu_runtime::map::PathGeometry) -> f32 {
    path.points.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum()
}
