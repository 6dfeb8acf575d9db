//! A synthetic traffic scene on the paper's intersection, written into the link as framed vehicle
//! reports: the stimulus that stands in for the vehicles' V2X radios.
//!
//! [`VEHICLES`] vehicles drive the paper's junction ([`rsu_runtime::map::paper_paths`]): nine per
//! approach lane, 17 m apart front to front, turning right, going straight or turning left in turn,
//! each approach at its own speed (7–10 m/s) and 4 m staggered against the previous one. They wrap
//! round the first 153 m of their paths (approach, junction and part of the exit), so the queues keep
//! their spacing while vehicles keep crossing the conflict zones. 36 vehicles are more than the
//! RSU's `N_MAX = 32` controlled slots, so every tick exercises the nearest-vehicle selection and
//! the over-capacity advisories as well as the graph build, the RGCN and the shield. (The shield is
//! conservative in traffic this dense: most vehicles get a local-planning advisory, a few an
//! acceleration.) Every report is tagged with its vehicle's key and carries the next sequence number, so
//! the RSU runs its real authentication on the scene.

use embedded_io::Write;
use heapless::Vec;
use rsu_runtime::auth::KeySet;
use rsu_runtime::map::{MAX_PATHS, PathGeometry, paper_paths};
use rsu_runtime::message::{Frame, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport, encode_cobs_frame};

/// Vehicles in the scene.
pub const VEHICLES: usize = 36;
/// Approach lanes (south, east, north, west), three movements each.
const APPROACHES: usize = 4;
/// Gap between consecutive vehicles of a lane, front to front, mm.
const SPACING_MM: u64 = 17_000;
/// Offset of each approach's queue against the previous approach's, mm.
const STAGGER_MM: u64 = 4_000;
/// Length of the stretch of path the queues wrap round, mm: nine vehicles 17 m apart.
const LOOP_MM: u64 = SPACING_MM * (VEHICLES / APPROACHES) as u64;

/// The scene: the centre-lines (for positions and headings) and each vehicle's start and speed.
pub struct Scene {
    paths: Vec<PathGeometry, MAX_PATHS>,
    /// The vehicles' side of the keys: each vehicle's key is derived from these, as provisioning does.
    keys: KeySet,
    /// Sequence number of the last report sent (one counter for all: each vehicle's still increases).
    sequence: u64,
}

impl Scene {
    /// The scene on [`paper_paths`], its vehicles keyed from `keys`. About 6 KiB: keep it in static
    /// storage.
    pub fn paper(keys: KeySet) -> Self {
        Self { paths: paper_paths(), keys, sequence: 0 }
    }

    /// The report of vehicle `k` at `now_ms`.
    fn report(&self, k: usize, now_ms: u64) -> Option<VehicleReport> {
        let (approach, rank) = (k % APPROACHES, k / APPROACHES);
        let path = 3 * approach + rank % 3;
        let geometry = self.paths.get(path)?;
        let speed_mps = 7 + approach as u64;
        // In whole millimetres (m/s × ms), so the position stays exact however long the unit runs.
        let start_mm = 5_000 + STAGGER_MM * approach as u64 + SPACING_MM * rank as u64;
        let position_m = ((start_mm + speed_mps * (now_ms % LOOP_MM)) % LOOP_MM) as f32 / 1000.0;
        let ([x_m, y_m], heading_rad) = geometry.pose_at(position_m);
        Some(VehicleReport {
            vehicle_id: 1000 + k as u32,
            timestamp_ms: now_ms,
            path: path as u8,
            position_m,
            x_m,
            y_m,
            heading_rad,
            speed_mps: speed_mps as f32,
            accel_mps2: 0.0,
            powertrain: if k.is_multiple_of(3) { Powertrain::Electric } else { Powertrain::Petrol },
        })
    }

    /// Writes every vehicle's report at `now_ms` into `link`, one authenticated COBS frame each.
    pub fn transmit<L: Write>(&mut self, link: &mut L, now_ms: u64) -> Result<(), L::Error> {
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        for k in 0..VEHICLES {
            let Some(report) = self.report(k, now_ms) else { continue };
            self.sequence += 1;
            let frame = Frame::new(Sender::Vehicle(report.vehicle_id), self.sequence, Message::Report(report));
            let key = self.keys.vehicle_key(report.vehicle_id);
            // A report always fits MAX_COBS_FRAME_LEN; a failure would only drop this one frame.
            if let Ok(bytes) = encode_cobs_frame(&frame, Some(&key), &mut buf) {
                link.write_all(bytes)?;
            }
        }
        Ok(())
    }
}
