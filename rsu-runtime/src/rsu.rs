//! The RSU loop: one tick per 100 ms over an embedded-io byte link. Read framed reports and operator
//! commands, keep the latest report per vehicle, build the graph, infer, shield, write advisories.
//!
//! Time comes from a [`Clock`] (embedded-hal 1.0 has none) and waiting from an embedded-hal
//! [`DelayNs`]. All state has fixed capacity: `N` controlled vehicles, `E` edges, `T` tracked vehicles.

use embedded_hal::delay::DelayNs;
use embedded_io::{Read, ReadReady, Write};
use heapless::Vec;

use crate::graph::{Graph, GraphError, Vehicle, select_nearest};
use crate::map::IntersectionMap;
use crate::message::{
    Advisory, AdvisoryKind, DecodeError, FrameAccumulator, LocalPlanningReason, MAX_COBS_FRAME_LEN, Message,
    OperatorCommand, VehicleReport, encode_cobs_frame,
};
use crate::model::Policy;
use crate::shield::{Shield, ShieldConfig, Verdict};

/// Most ω presets (deployable Pareto policies) an RSU holds.
pub const MAX_POLICIES: usize = 16;

/// A monotonic millisecond clock.
pub trait Clock {
    /// Milliseconds since an arbitrary start; never decreases.
    fn now_ms(&mut self) -> u64;
}

/// Loop parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RsuConfig {
    /// Tick period, ms.
    pub period_ms: u32,
    /// A vehicle silent for longer than this is dropped, ms.
    pub stale_after_ms: u64,
    /// Validity of an acceleration advisory, ms.
    pub advisory_valid_ms: u16,
    /// Most bytes read from the link in one tick (bounds the tick's time under a flood).
    pub max_read_per_tick: usize,
    /// Initial ω.
    pub omega: f32,
    /// Run the safety shield. Off only for measuring what the policy alone does (`--shield off`):
    /// accelerations are then just clamped, and NaN or infinite outputs still become local planning.
    pub shield: bool,
}

impl Default for RsuConfig {
    fn default() -> Self {
        Self {
            period_ms: 100,
            stale_after_ms: 500,
            advisory_valid_ms: 200,
            max_read_per_tick: 16 * 1024,
            omega: 0.5,
            shield: true,
        }
    }
}

/// Counters of everything the RSU did or refused.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RsuStats {
    /// Ticks run.
    pub ticks: u64,
    /// Vehicle reports accepted.
    pub reports: u64,
    /// Frames rejected by the decoder.
    pub rejected_frames: u64,
    /// Reports on a path the map lacks.
    pub rejected_unknown_path: u64,
    /// Reports refused because the tracking table was full.
    pub rejected_table_full: u64,
    /// Operator commands applied.
    pub operator_commands: u64,
    /// Operator commands refused (unknown policy index).
    pub rejected_operator: u64,
    /// Vehicles dropped for silence.
    pub stale_dropped: u64,
    /// Acceleration advisories sent.
    pub advised: u64,
    /// Local-planning advisories sent.
    pub local_planning: u64,
}

#[derive(Clone, Copy, Debug)]
struct Tracked {
    report: VehicleReport,
    received_ms: u64,
}

/// What one tick did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickSummary {
    /// Vehicles in the graph.
    pub controlled: usize,
    /// Acceleration advisories written.
    pub advised: usize,
    /// Local-planning advisories written.
    pub local_planning: usize,
}

/// Why a tick failed.
#[derive(Debug)]
pub enum RsuError<E> {
    /// The link failed.
    Link(E),
}

/// The roadside unit.
pub struct Rsu<'m, P, const N: usize, const E: usize, const T: usize> {
    map: &'m IntersectionMap,
    policy: P,
    shield: Shield<N>,
    graph: Graph<N, E>,
    config: RsuConfig,
    omega: f32,
    policies: Vec<f32, MAX_POLICIES>,
    tracked: Vec<Tracked, T>,
    accumulator: FrameAccumulator<MAX_COBS_FRAME_LEN>,
    stats: RsuStats,
}

impl<'m, P: Policy<N, E>, const N: usize, const E: usize, const T: usize> Rsu<'m, P, N, E, T> {
    /// An RSU for `map` running `policy`; `policies` are the ω presets operators may select by index.
    pub fn new(map: &'m IntersectionMap, policy: P, config: RsuConfig, policies: &[f32]) -> Self {
        let (a_min, a_max) = policy.bounds();
        let mut presets = Vec::new();
        for &w in policies.iter().filter(|w| (0.0..=1.0).contains(*w)).take(MAX_POLICIES) {
            let _ = presets.push(w);
        }
        let omega = if (0.0..=1.0).contains(&config.omega) { config.omega } else { 0.5 };
        Self {
            map,
            policy,
            shield: Shield::new(ShieldConfig::new(map.speed_limit_mps(), a_min, a_max)),
            graph: Graph::new(),
            config,
            omega,
            policies: presets,
            tracked: Vec::new(),
            accumulator: FrameAccumulator::new(),
            stats: RsuStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> RsuStats {
        self.stats
    }

    /// The ω in force.
    pub fn omega(&self) -> f32 {
        self.omega
    }

    /// The graph of the last tick.
    pub fn graph(&self) -> &Graph<N, E> {
        &self.graph
    }

    /// Handles one decoded message (or decode error).
    pub fn accept(&mut self, message: Result<Message, DecodeError>, now_ms: u64) {
        match message {
            Err(_) => self.stats.rejected_frames += 1,
            Ok(Message::Report(report)) => self.accept_report(report, now_ms),
            Ok(Message::Operator(OperatorCommand::SetOmega(omega))) => {
                self.omega = omega; // validated by the decoder
                self.stats.operator_commands += 1;
            }
            Ok(Message::Operator(OperatorCommand::SelectPolicy(index))) => match self.policies.get(index as usize) {
                Some(&omega) => {
                    self.omega = omega;
                    self.stats.operator_commands += 1;
                }
                None => self.stats.rejected_operator += 1,
            },
            // Advisories are what this RSU sends; one arriving is another RSU's or an echo.
            Ok(Message::Advisory(_)) => self.stats.rejected_frames += 1,
        }
    }

    fn accept_report(&mut self, report: VehicleReport, now_ms: u64) {
        if self.map.path(report.path).is_none() {
            self.stats.rejected_unknown_path += 1;
            return;
        }
        let entry = Tracked { report, received_ms: now_ms };
        if let Some(t) = self.tracked.iter_mut().find(|t| t.report.vehicle_id == report.vehicle_id) {
            *t = entry;
        } else if self.tracked.push(entry).is_err() {
            self.stats.rejected_table_full += 1;
            return;
        }
        self.stats.reports += 1;
    }

    /// One decision step at `now_ms`: read what the link has, decide, write advisories.
    pub fn tick<L: Read + ReadReady + Write>(
        &mut self,
        link: &mut L,
        now_ms: u64,
    ) -> Result<TickSummary, RsuError<L::Error>> {
        self.stats.ticks += 1;
        let mut buf = [0u8; 256];
        let mut budget = self.config.max_read_per_tick;
        while budget > 0 && link.read_ready().map_err(RsuError::Link)? {
            let want = buf.len().min(budget);
            let n = link.read(&mut buf[..want]).map_err(RsuError::Link)?;
            if n == 0 {
                break;
            }
            budget -= n;
            let mut accumulator = core::mem::take(&mut self.accumulator);
            accumulator.feed(&buf[..n], |m| self.accept(m, now_ms));
            self.accumulator = accumulator;
        }
        self.decide(now_ms, |advisory| {
            let mut frame = [0u8; MAX_COBS_FRAME_LEN];
            match encode_cobs_frame(&Message::Advisory(*advisory), &mut frame) {
                Ok(bytes) => link.write_all(bytes).map_err(RsuError::Link),
                Err(_) => Ok(()), // MAX_COBS_FRAME_LEN always fits a frame
            }
        })
    }

    /// Decides for the tracked vehicles and hands each advisory to `emit`: [`Rsu::observe`], then
    /// [`Rsu::act`].
    pub fn decide<X>(
        &mut self,
        now_ms: u64,
        mut emit: impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<TickSummary, X> {
        let observed = self.observe(now_ms, &mut emit)?;
        let acted = self.act(now_ms, &mut emit)?;
        Ok(TickSummary {
            controlled: acted.controlled,
            advised: observed.advised + acted.advised,
            local_planning: observed.local_planning + acted.local_planning,
        })
    }

    /// First half of a decision: drops silent vehicles, keeps the `N` nearest the junction and builds the
    /// graph of them ([`Rsu::graph`]); vehicles beyond capacity (or all, if the graph cannot be built) are
    /// told to plan locally through `emit`. A learner observes the graph between this and [`Rsu::act`].
    pub fn observe<X>(
        &mut self,
        now_ms: u64,
        mut emit: impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<TickSummary, X> {
        let stale_after = self.config.stale_after_ms;
        let before = self.tracked.len();
        self.tracked.retain(|t| now_ms.saturating_sub(t.received_ms) <= stale_after);
        self.stats.stale_dropped += (before - self.tracked.len()) as u64;

        let mut all: Vec<Vehicle, T> = Vec::new();
        for t in &self.tracked {
            let _ = all.push(Vehicle::from_report(&t.report));
        }
        let mut kept: Vec<Vehicle, N> = Vec::new();
        let mut dropped: Vec<u32, T> = Vec::new();
        select_nearest(self.map, &all, &mut kept, &mut dropped);
        let mut summary = TickSummary::default();
        for &id in &dropped {
            let kind = AdvisoryKind::UseLocalPlanning(LocalPlanningReason::OverCapacity);
            self.send(now_ms, id, kind, &mut summary, &mut emit)?;
        }
        // Duplicates cannot occur (the table is keyed by id), paths are checked on arrival and ω is
        // validated; should the build still fail, refuse every vehicle rather than guess.
        if let Err(GraphError::TooManyVehicles | GraphError::DuplicateVehicle { .. } | GraphError::Omega)
        | Err(GraphError::UnknownPath { .. }) = self.graph.build(self.map, &kept, self.omega)
        {
            for v in &kept {
                let kind = AdvisoryKind::UseLocalPlanning(LocalPlanningReason::InvalidReport);
                self.send(now_ms, v.id, kind, &mut summary, &mut emit)?;
            }
        }
        summary.controlled = self.graph.nodes().len();
        Ok(summary)
    }

    /// Second half of a decision: infers on the graph [`Rsu::observe`] built, shields, and hands one
    /// advisory per graph vehicle to `emit`.
    pub fn act<X>(&mut self, now_ms: u64, mut emit: impl FnMut(&Advisory) -> Result<(), X>) -> Result<TickSummary, X> {
        let mut summary = TickSummary { controlled: self.graph.nodes().len(), ..TickSummary::default() };
        let mut proposed = [f32::NAN; N];
        if self.policy.infer(&self.graph, &mut proposed).is_err() {
            proposed = [f32::NAN; N];
        }
        let mut verdicts = [Verdict::LocalPlanning(LocalPlanningReason::OverCapacity); N];
        if self.config.shield {
            self.shield.check(self.map, &self.graph, &proposed, &mut verdicts);
        } else {
            self.shield.clamp_only(&self.graph, &proposed, &mut verdicts);
        }
        let valid_for_ms = self.config.advisory_valid_ms;
        for (slot, verdict) in verdicts.iter().enumerate().take(self.graph.nodes().len()) {
            let kind = match *verdict {
                Verdict::Advise(accel_mps2) => AdvisoryKind::Accelerate { accel_mps2, valid_for_ms },
                Verdict::LocalPlanning(reason) => AdvisoryKind::UseLocalPlanning(reason),
            };
            // `send` needs `&mut self`, so the id is read out of the graph first.
            let id = self.graph.nodes()[slot].vehicle.id;
            self.send(now_ms, id, kind, &mut summary, &mut emit)?;
        }
        Ok(summary)
    }

    fn send<X>(
        &mut self,
        now_ms: u64,
        vehicle_id: u32,
        kind: AdvisoryKind,
        summary: &mut TickSummary,
        emit: &mut impl FnMut(&Advisory) -> Result<(), X>,
    ) -> Result<(), X> {
        match kind {
            AdvisoryKind::Accelerate { .. } => {
                summary.advised += 1;
                self.stats.advised += 1;
            }
            AdvisoryKind::UseLocalPlanning(_) => {
                summary.local_planning += 1;
                self.stats.local_planning += 1;
            }
        }
        emit(&Advisory { vehicle_id, timestamp_ms: now_ms, kind })
    }

    /// Runs `ticks` ticks (forever with `None`), one per period.
    pub fn run<L, D, C>(
        &mut self,
        link: &mut L,
        delay: &mut D,
        clock: &mut C,
        ticks: Option<u64>,
    ) -> Result<(), RsuError<L::Error>>
    where
        L: Read + ReadReady + Write,
        D: DelayNs,
        C: Clock,
    {
        let period = self.config.period_ms as u64;
        let mut deadline = clock.now_ms();
        let mut done = 0;
        while ticks.is_none_or(|t| done < t) {
            let now = clock.now_ms();
            self.tick(link, now)?;
            done += 1;
            // Fixed-rate schedule; after an overrun, restart from now instead of bursting to catch up.
            deadline = (deadline + period).max(now);
            let after = clock.now_ms();
            if deadline > after {
                delay.delay_ms((deadline - after) as u32);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Powertrain;

    /// A policy that proposes a constant, to test the loop without weights.
    struct Constant(f32);
    impl<const N: usize, const E: usize> Policy<N, E> for Constant {
        type Error = ();
        fn infer(&mut self, g: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), ()> {
            *out = [0.0; N];
            out[..g.nodes().len()].iter_mut().for_each(|a| *a = self.0);
            Ok(())
        }
        fn bounds(&self) -> (f32, f32) {
            (-5.0, 5.0)
        }
    }

    /// An in-memory link.
    struct Link {
        rx: heapless::Deque<u8, 8192>,
        tx: heapless::Vec<u8, 8192>,
    }
    impl embedded_io::ErrorType for Link {
        type Error = core::convert::Infallible;
    }
    impl Read for Link {
        fn read(&mut self, buf: &mut [u8]) -> Result<usize, Self::Error> {
            let mut n = 0;
            while n < buf.len() {
                match self.rx.pop_front() {
                    Some(b) => buf[n] = b,
                    None => break,
                }
                n += 1;
            }
            Ok(n)
        }
    }
    impl ReadReady for Link {
        fn read_ready(&mut self) -> Result<bool, Self::Error> {
            Ok(!self.rx.is_empty())
        }
    }
    impl Write for Link {
        fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
            let n = buf.len().min(self.tx.capacity() - self.tx.len());
            let _ = self.tx.extend_from_slice(&buf[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> Result<(), Self::Error> {
            Ok(())
        }
    }

    fn report(id: u32, path: u8, s: f32) -> Message {
        Message::Report(VehicleReport {
            vehicle_id: id,
            timestamp_ms: 0,
            path,
            position_m: s,
            x_m: 0.0,
            y_m: 0.0,
            heading_rad: 0.0,
            speed_mps: 5.0,
            accel_mps2: 0.0,
            powertrain: Powertrain::Petrol,
        })
    }

    fn send(link: &mut Link, m: &Message) {
        let mut buf = [0u8; MAX_COBS_FRAME_LEN];
        let bytes = encode_cobs_frame(m, &mut buf).unwrap();
        for &b in bytes.iter() {
            link.rx.push_back(b).unwrap();
        }
    }

    fn advisories(link: &mut Link) -> heapless::Vec<Advisory, 64> {
        let mut out = heapless::Vec::new();
        let mut acc = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
        acc.feed(&link.tx, |m| {
            if let Ok(Message::Advisory(a)) = m {
                out.push(a).unwrap();
            }
        });
        link.tx.clear();
        out
    }

    #[test]
    fn tick_answers_every_reporting_vehicle() {
        let map = IntersectionMap::paper();
        let mut rsu: Rsu<'_, _, 4, 12, 16> = Rsu::new(&map, Constant(1.0), RsuConfig::default(), &[0.1, 0.9]);
        let mut link = Link { rx: heapless::Deque::new(), tx: heapless::Vec::new() };
        for id in 0..6 {
            send(&mut link, &report(id, (id % 12) as u8, 10.0 + 10.0 * id as f32));
        }
        send(&mut link, &report(99, 200, 10.0)); // unknown path
        link.rx.push_back(0x42).unwrap(); // garbage frame
        link.rx.push_back(0x00).unwrap();
        send(&mut link, &Message::Operator(OperatorCommand::SelectPolicy(1)));
        let summary = rsu.tick(&mut link, 1000).unwrap();
        assert_eq!(summary, TickSummary { controlled: 4, advised: 4, local_planning: 2 });
        let out = advisories(&mut link);
        assert_eq!(out.len(), 6);
        // The two farthest (ids 0 and 1, at s = 10 and 20) are over capacity.
        for a in &out {
            match a.kind {
                AdvisoryKind::UseLocalPlanning(LocalPlanningReason::OverCapacity) => assert!(a.vehicle_id < 2),
                AdvisoryKind::Accelerate { accel_mps2, .. } => assert_eq!(accel_mps2, 1.0),
                other => panic!("unexpected {other:?}"),
            }
        }
        let stats = rsu.stats();
        assert_eq!((stats.rejected_unknown_path, stats.rejected_frames, stats.operator_commands), (1, 1, 1));
        assert_eq!(rsu.omega(), 0.9);
    }

    #[test]
    fn shield_off_only_clamps() {
        let map = IntersectionMap::paper();
        // Two vehicles 1 m apart on one path: the shield rejects both, clamping alone does not.
        for (shield, advised) in [(true, 0), (false, 2)] {
            let config = RsuConfig { shield, ..RsuConfig::default() };
            let mut rsu: Rsu<'_, _, 4, 12, 16> = Rsu::new(&map, Constant(9.0), config, &[]);
            let mut link = Link { rx: heapless::Deque::new(), tx: heapless::Vec::new() };
            send(&mut link, &report(1, 1, 50.0));
            send(&mut link, &report(2, 1, 51.0));
            assert_eq!(rsu.tick(&mut link, 0).unwrap().advised, advised);
            for a in advisories(&mut link) {
                if let AdvisoryKind::Accelerate { accel_mps2, .. } = a.kind {
                    assert_eq!(accel_mps2, 5.0);
                }
            }
        }
    }

    #[test]
    fn silent_vehicles_are_dropped() {
        let map = IntersectionMap::paper();
        let mut rsu: Rsu<'_, _, 4, 12, 16> = Rsu::new(&map, Constant(0.0), RsuConfig::default(), &[]);
        let mut link = Link { rx: heapless::Deque::new(), tx: heapless::Vec::new() };
        send(&mut link, &report(1, 1, 50.0));
        assert_eq!(rsu.tick(&mut link, 0).unwrap().controlled, 1);
        assert_eq!(rsu.tick(&mut link, 400).unwrap().controlled, 1);
        assert_eq!(rsu.tick(&mut link, 600).unwrap().controlled, 0);
        assert_eq!(rsu.stats().stale_dropped, 1);
        send(&mut link, &Message::Operator(OperatorCommand::SelectPolicy(3)));
        rsu.tick(&mut link, 700).unwrap();
        assert_eq!(rsu.stats().rejected_operator, 1);
    }
}
