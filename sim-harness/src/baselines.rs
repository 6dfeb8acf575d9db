//! Baselines the learned controller is compared against.
//!
//! * **SUMO-internal** ([`run_sumo_baseline`]): the scenario with another centre-junction control (priority,
//!   all-way stop, actuated traffic light, …), run by plain `sumo -c` with SUMO's own drivers, no TraCI.
//! * **FCFS reservations** ([`FcfsPolicy`], [`run_fcfs_baseline`]): a first-come-first-served reservation
//!   scheme at conflict-point level after Dresner & Stone, run as a [`Policy`] through the RSU in the closed loop
//!   (so the RSU's shield, when on, remains the final check).
//! * **Shield alone** ([`FullThrottlePolicy`], [`run_shield_full_throttle_baseline`], `shield_full_throttle`):
//!   the RSU's closed loop with the shield on and a policy that always proposes full acceleration, so every
//!   decision is the shield's. A learned policy has to beat it to show that it adds anything to the shield.
//!
//! Every baseline is summarised the same way ([`BaselineResult::from_tripinfos`]) from SUMO's tripinfo output,
//! with the vehicles the scenario planned ([`BaselineResult::planned`]) and the run's settings beside it.
//!
//! # The FCFS scheme
//!
//! Time is the policy's own clock, one [`DT_S`] per call of [`Policy::infer`] (the RSU calls it every period).
//!
//! 1. **Request.** A vehicle requests when its front comes within [`REQUEST_LINE_M`] of the stop line; the
//!    request time and then the vehicle id fix its FCFS rank.
//! 2. **Occupancy windows.** For every other path `q` with a conflict point (crossing or merge) the vehicle's
//!    window at that point is `[t_enter − M, t_exit + M]` ([`TIME_MARGIN_S`]), where the front reaches
//!    `s_c − SPACE_MARGIN_M` at `t_enter` and the rear clears `s_c + SPACE_MARGIN_M` at `t_exit`. A vehicle that
//!    may still be delayed and crosses the stop line no earlier than its slot `T` gets the conservative window
//!    `t_enter = T + d/v_lim` (it cannot be faster than the limit) and `t_exit = T + ` the time to cover the
//!    distance from rest at [`A_SLOW_MPS2`]. A granted vehicle's windows come from its current state: fastest
//!    progress (full acceleration to the limit) for `t_enter`, slow progress ([`A_SLOW_MPS2`]) for `t_exit`.
//! 3. **Scheduling, every period.** Granted vehicles are placed first, then waiting ones in FCFS order; each
//!    waiting vehicle gets the earliest slot `T` ≥ (its earliest possible arrival at the stop line, its
//!    same-lane leader's slot + [`HEADWAY_S`]) whose windows overlap no window placed before it.
//! 4. **Grant.** A waiting vehicle whose slot is not later than its earliest arrival, whose leader on the lane is
//!    granted (or gone) and which is within the commit distance of the stop line is granted if its own
//!    current-state windows overlap no window placed before it. Granted is final: the vehicle drives at the
//!    limit and is never re-planned behind others.
//! 5. **Driving.** A waiting vehicle tracks `v = distance / time to slot` and may never pass the stop line (it
//!    brakes to stop 0.5 m before it once its comfortable braking distance is reached). Everyone keeps an
//!    IDM gap to each same-lane leader the graph names; the advice is the minimum of all terms, clamped into
//!    [`bounds`](Policy::bounds).
//! 6. **Release.** A vehicle whose rear is past its last conflict point (plus margin) leaves the table;
//!    vehicles no longer in the graph are dropped. The table never holds more than the graph's `N` vehicles.

use std::collections::BTreeMap;
use std::path::Path;

use rsu_runtime::graph::{E_MAX, Graph, N_MAX, RelationKind, VEHICLE_LENGTH_M, Vehicle};
use rsu_runtime::map::{ConflictKind, IntersectionMap, MAX_PATHS};
use rsu_runtime::model::Policy;
use serde::Serialize;

use crate::closed_loop::{self, Coupling, LoopConfig};
use crate::metrics::{ServedDemand, TripMetrics};
use crate::scenario::{self, Demand, JunctionControl, PlannedVehicle, PoissonForm, Powertrain, ScenarioSpec, TripInfo};

/// Decision period, s (the policy's clock advances this much per call).
pub const DT_S: f64 = 0.1;
/// Distance before the stop line at which a vehicle requests a reservation, m.
pub const REQUEST_LINE_M: f64 = 60.0;
/// Spatial margin around a conflict point, m (each side, on top of the vehicle length behind it).
pub const SPACE_MARGIN_M: f64 = 2.5;
/// Time margin added on both sides of every window, s.
pub const TIME_MARGIN_S: f64 = 0.4;
/// Extra margin behind the window at a merge point, s (the follower then car-follows).
pub const MERGE_EXTRA_S: f64 = 0.6;
/// Slowest acceleration assumed for a vehicle leaving a conflict zone, m/s².
pub const A_SLOW_MPS2: f64 = 1.5;
/// Comfortable braking used for the commit distance and the stop-line constraint, m/s².
pub const B_COMFORT_MPS2: f64 = 2.5;
/// Minimum time between the slots of two vehicles of one approach lane, s.
pub const HEADWAY_S: f64 = 1.0;
/// Output bounds `(a_min, a_max)`, m/s² (the scenario's vehicle type: accel 2.6, decel 4.5).
pub const BOUNDS: (f32, f32) = (-4.5, 2.6);
/// The tensor contract's action bounds `(A_MIN, A_MAX)`, m/s² (`onnx/README.md`: the exported actor's
/// `rsu.a_min` / `rsu.a_max`, −5 and 5; `serve`'s default `--a-min` / `--a-max`). The RSU's shield clamps into
/// its policy's bounds, so a baseline with these bounds is shielded exactly as the learned actor is.
pub const CONTRACT_BOUNDS: (f32, f32) = (-5.0, 5.0);
/// IDM desired time headway, s.
const IDM_T_S: f64 = 1.2;
/// IDM standstill gap, m.
const IDM_S0_M: f64 = 2.5;
/// Slack when comparing a slot with the earliest arrival, s.
const GO_SLACK_S: f64 = 0.1;

/// A window `[start, end]`, s on the policy's clock.
pub type Window = (f64, f64);

/// One vehicle's entry in the reservation table.
#[derive(Clone, Debug, PartialEq)]
pub struct Reservation {
    /// Path.
    pub path: u8,
    /// Time of the request, s (FCFS rank, ties by id).
    pub requested_s: f64,
    /// Granted: committed to cross at once.
    pub granted: bool,
    /// Slot: earliest time the front may pass the stop line, s.
    pub slot_s: f64,
    /// Occupancy window at the conflict point with each other path (index = the other path).
    pub windows: [Option<Window>; MAX_PATHS],
}

/// The FCFS reservation baseline as a policy (see the module documentation).
pub struct FcfsPolicy<'m> {
    map: &'m IntersectionMap,
    /// `(s on p, s on q, is merge)` of the conflict point of paths `p` and `q`.
    conflicts: [[Option<(f64, f64, bool)>; MAX_PATHS]; MAX_PATHS],
    /// Last conflict point along each path, m.
    last_conflict_m: [f64; MAX_PATHS],
    table: BTreeMap<u32, Reservation>,
    ticks: u64,
}

impl<'m> FcfsPolicy<'m> {
    /// A policy with an empty table over `map`.
    pub fn new(map: &'m IntersectionMap) -> Self {
        let mut conflicts = [[None; MAX_PATHS]; MAX_PATHS];
        let mut last_conflict_m = [0.0; MAX_PATHS];
        for (p, last) in last_conflict_m.iter_mut().enumerate().take(map.path_count()) {
            *last = map.path(p as u8).map_or(0.0, |x| f64::from(x.entry_m));
        }
        for c in map.conflicts() {
            let (a, b) = (usize::from(c.path_a), usize::from(c.path_b));
            if a >= MAX_PATHS || b >= MAX_PATHS || a == b {
                continue;
            }
            let merge = c.kind == ConflictKind::Merge;
            let (sa, sb) = (f64::from(c.s_a_m), f64::from(c.s_b_m));
            conflicts[a][b] = Some((sa, sb, merge));
            conflicts[b][a] = Some((sb, sa, merge));
            last_conflict_m[a] = last_conflict_m[a].max(sa);
            last_conflict_m[b] = last_conflict_m[b].max(sb);
        }
        Self { map, conflicts, last_conflict_m, table: BTreeMap::new(), ticks: 0 }
    }

    /// The policy's clock, s.
    pub fn now_s(&self) -> f64 {
        self.ticks as f64 * DT_S
    }

    /// The reservation of a vehicle, if it holds one.
    pub fn reservation(&self, vehicle_id: u32) -> Option<&Reservation> {
        self.table.get(&vehicle_id)
    }

    /// Vehicles in the table.
    pub fn table_len(&self) -> usize {
        self.table.len()
    }

    fn speed_limit(&self) -> f64 {
        f64::from(self.map.speed_limit_mps())
    }

    fn entry_m(&self, path: u8) -> f64 {
        self.map.path(path).map_or(0.0, |p| f64::from(p.entry_m))
    }

    /// The zone `(front reaches, rear clears)` of the conflict point of `p` with `q`, as `s` of the front.
    fn zone(&self, p: u8, q: u8) -> Option<(f64, f64, bool)> {
        let (s, _, merge) = self.conflicts[usize::from(p)][usize::from(q)]?;
        Some((s - SPACE_MARGIN_M, s + f64::from(VEHICLE_LENGTH_M) + SPACE_MARGIN_M, merge))
    }

    /// Windows of a vehicle that crosses the stop line no earlier than `slot` (delayable).
    fn slot_windows(&self, path: u8, slot: f64) -> [Option<Window>; MAX_PATHS] {
        let entry = self.entry_m(path);
        let v_lim = self.speed_limit();
        let mut out = [None; MAX_PATHS];
        for (q, w) in out.iter_mut().enumerate() {
            let Some((s_in, s_out, merge)) = self.zone(path, q as u8) else { continue };
            let enter = slot + (s_in - entry).max(0.0) / v_lim;
            let exit = slot + travel_time((s_out - entry).max(0.0), 0.0, v_lim, A_SLOW_MPS2);
            *w = Some(pad(enter, exit, merge));
        }
        out
    }

    /// Windows of a granted vehicle from its current state.
    fn state_windows(&self, v: &Vehicle, now: f64) -> [Option<Window>; MAX_PATHS] {
        let v_lim = self.speed_limit();
        let (s, speed) = (f64::from(v.s_m), f64::from(v.speed_mps).max(0.0));
        let mut out = [None; MAX_PATHS];
        for (q, w) in out.iter_mut().enumerate() {
            let Some((s_in, s_out, merge)) = self.zone(v.path, q as u8) else { continue };
            if s >= s_out {
                continue;
            }
            let enter = now + travel_time((s_in - s).max(0.0), speed, v_lim, f64::from(BOUNDS.1));
            let exit = now + travel_time(s_out - s, speed, v_lim, A_SLOW_MPS2);
            *w = Some(pad(enter, exit, merge));
        }
        out
    }

    /// Whether `windows` (of a vehicle on `path`) overlap any of `placed`.
    fn overlaps(
        &self,
        path: u8,
        windows: &[Option<Window>; MAX_PATHS],
        placed: &[(u8, [Option<Window>; MAX_PATHS])],
    ) -> bool {
        placed.iter().any(|(q, theirs)| {
            *q != path
                && !self.same_approach(path, *q)
                && matches!((windows[usize::from(*q)], theirs[usize::from(path)]), (Some(a), Some(b)) if a.0 < b.1 && b.0 < a.1)
        })
    }

    fn same_approach(&self, p: u8, q: u8) -> bool {
        matches!((self.map.path(p), self.map.path(q)), (Some(a), Some(b)) if a.approach == b.approach)
    }

    /// Earliest slot ≥ `earliest` whose windows overlap nothing in `placed`.
    fn earliest_slot(&self, path: u8, earliest: f64, placed: &[(u8, [Option<Window>; MAX_PATHS])]) -> f64 {
        let at_zero = self.slot_windows(path, 0.0);
        let mut candidates = vec![earliest];
        for (q, theirs) in placed {
            if let (Some(mine), Some(b)) = (at_zero[usize::from(*q)], theirs[usize::from(path)]) {
                // Entering exactly when the other window ends.
                let t = b.1 - mine.0;
                if t > earliest {
                    candidates.push(t);
                }
            }
        }
        candidates.sort_by(f64::total_cmp);
        candidates.into_iter().find(|&t| !self.overlaps(path, &self.slot_windows(path, t), placed)).unwrap_or(earliest)
    }

    /// One scheduling round (steps 1–4 and release of the module documentation).
    fn schedule(&mut self, vehicles: &[Vehicle], now: f64) {
        self.table.retain(|id, _| vehicles.iter().any(|v| v.id == *id));
        for v in vehicles {
            let Some(path) = self.map.path(v.path) else { continue };
            let s = f64::from(v.s_m);
            let released = s - f64::from(VEHICLE_LENGTH_M) > self.last_conflict_m[usize::from(v.path)] + SPACE_MARGIN_M;
            if released {
                self.table.remove(&v.id);
                continue;
            }
            let distance = f64::from(path.entry_m) - s;
            if distance <= REQUEST_LINE_M && !self.table.contains_key(&v.id) {
                self.table.insert(
                    v.id,
                    Reservation {
                        path: v.path,
                        requested_s: now,
                        // Already past the line (e.g. first seen there): nothing can hold it any more.
                        granted: distance < 0.0,
                        slot_s: now,
                        windows: [None; MAX_PATHS],
                    },
                );
            }
        }
        let by_id: BTreeMap<u32, &Vehicle> = vehicles.iter().map(|v| (v.id, v)).collect();
        let mut order: Vec<(bool, f64, u32)> =
            self.table.iter().map(|(id, r)| (!r.granted, r.requested_s, *id)).collect();
        order.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        let v_lim = self.speed_limit();
        let mut placed: Vec<(u8, [Option<Window>; MAX_PATHS])> = Vec::with_capacity(order.len());
        // (approach, s, slot, granted) of the vehicles placed so far, for the same-lane headway.
        let mut lane_slots: Vec<(u8, f64, f64, bool)> = Vec::with_capacity(order.len());
        for (_, _, id) in order {
            let Some(&v) = by_id.get(&id) else { continue };
            let Some(path) = self.map.path(v.path) else { continue };
            let entry = f64::from(path.entry_m);
            let s = f64::from(v.s_m);
            let speed = f64::from(v.speed_mps).max(0.0);
            let distance = entry - s;
            let earliest_arrival = now + travel_time(distance.max(0.0), speed, v_lim, f64::from(BOUNDS.1));
            let granted = self.table[&id].granted;
            if granted {
                let windows = self.state_windows(v, now);
                placed.push((v.path, windows));
                lane_slots.push((path.approach, s, earliest_arrival, true));
                if let Some(r) = self.table.get_mut(&id) {
                    r.windows = windows;
                    r.slot_s = earliest_arrival;
                }
                continue;
            }
            let mut earliest = earliest_arrival;
            let mut leader_waiting = false;
            for &(approach, s_other, slot, other_granted) in &lane_slots {
                if approach == path.approach && s_other > s && s_other < entry {
                    earliest = earliest.max(slot + HEADWAY_S);
                    leader_waiting |= !other_granted;
                }
            }
            let slot = self.earliest_slot(v.path, earliest, &placed);
            let commit_m = speed * speed / (2.0 * B_COMFORT_MPS2) + speed * 0.3 + 4.0;
            let mut windows = self.slot_windows(v.path, slot);
            let mut now_granted = false;
            if slot <= earliest_arrival + GO_SLACK_S && !leader_waiting && distance <= commit_m {
                let current = self.state_windows(v, now);
                if !self.overlaps(v.path, &current, &placed) {
                    windows = current;
                    now_granted = true;
                }
            }
            placed.push((v.path, windows));
            lane_slots.push((path.approach, s, slot, now_granted));
            if let Some(r) = self.table.get_mut(&id) {
                r.granted = now_granted;
                r.slot_s = slot;
                r.windows = windows;
            }
        }
    }

    /// The advised acceleration of a vehicle from its reservation (step 5, without car following).
    fn plan_accel(&self, v: &Vehicle, now: f64) -> f64 {
        let v_lim = self.speed_limit();
        let speed = f64::from(v.speed_mps).max(0.0);
        let a_max = f64::from(BOUNDS.1);
        let free = a_max * (1.0 - (speed / v_lim).powi(4));
        let Some(r) = self.table.get(&v.id) else { return free };
        if r.granted {
            return free;
        }
        let distance = self.entry_m(v.path) - f64::from(v.s_m);
        let to_slot = r.slot_s - now;
        let mut a = free;
        if to_slot > DT_S {
            let target = (distance.max(0.0) / to_slot).min(v_lim);
            a = a.min((target - speed) / 1.0);
        }
        // Never past the stop line without a grant.
        let stop_room = (distance - 0.5).max(0.05);
        let needed = speed * speed / (2.0 * stop_room);
        if needed >= B_COMFORT_MPS2 || distance < 0.5 {
            a = a.min(-needed);
        }
        a
    }
}

/// `[enter − M, exit + M]`, with the merge extra behind.
fn pad(enter: f64, exit: f64, merge: bool) -> Window {
    (enter - TIME_MARGIN_S, exit + TIME_MARGIN_S + if merge { MERGE_EXTRA_S } else { 0.0 })
}

/// Time to cover `d` ≥ 0 m from speed `v0`, accelerating at `a` up to `v_max` and then cruising.
pub fn travel_time(d: f64, v0: f64, v_max: f64, a: f64) -> f64 {
    if d <= 0.0 {
        return 0.0;
    }
    let v0 = v0.max(0.0);
    if v0 >= v_max {
        return d / v0;
    }
    let d_acc = (v_max * v_max - v0 * v0) / (2.0 * a);
    if d <= d_acc { ((v0 * v0 + 2.0 * a * d).sqrt() - v0) / a } else { (v_max - v0) / a + (d - d_acc) / v_max }
}

/// IDM acceleration of a follower at `speed` behind a leader `gap` m ahead (bumper to bumper) at `leader_speed`.
pub fn idm_accel(speed: f64, leader_speed: f64, gap: f64, v_lim: f64) -> f64 {
    let a = f64::from(BOUNDS.1);
    let b = B_COMFORT_MPS2;
    let desired = IDM_S0_M + (speed * IDM_T_S + speed * (speed - leader_speed) / (2.0 * (a * b).sqrt())).max(0.0);
    a * (1.0 - (speed / v_lim).powi(4) - (desired / gap.max(0.1)).powi(2))
}

impl<const N: usize, const E: usize> Policy<N, E> for FcfsPolicy<'_> {
    type Error = core::convert::Infallible;

    fn bounds(&self) -> (f32, f32) {
        BOUNDS
    }

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [0.0; N];
        self.ticks += 1;
        let now = self.now_s();
        let vehicles: Vec<Vehicle> = graph.nodes().iter().map(|n| n.vehicle).collect();
        self.schedule(&vehicles, now);
        let v_lim = self.speed_limit();
        for (slot, node) in graph.nodes().iter().enumerate() {
            let v = &node.vehicle;
            let mut a = self.plan_accel(v, now);
            // Same-lane leaders: edges leader → follower, the follower aggregates.
            for e in graph.edges().iter().filter(|e| usize::from(e.target) == slot) {
                if e.relation.kind() != RelationKind::SameLane {
                    continue;
                }
                let leader = &graph.nodes()[usize::from(e.source)].vehicle;
                if let Some(gap) = self.lane_gap(leader, v) {
                    a = a.min(idm_accel(f64::from(v.speed_mps), f64::from(leader.speed_mps), gap, v_lim));
                }
            }
            out[slot] = a.clamp(f64::from(BOUNDS.0), f64::from(BOUNDS.1)) as f32;
        }
        Ok(())
    }
}

impl FcfsPolicy<'_> {
    /// Bumper-to-bumper gap from `follower` to `leader` along their shared lane.
    fn lane_gap(&self, leader: &Vehicle, follower: &Vehicle) -> Option<f64> {
        let (pl, pf) = (self.map.path(leader.path)?, self.map.path(follower.path)?);
        let (sl, sf) = (f64::from(leader.s_m), f64::from(follower.s_m));
        let along = if leader.path == follower.path || pl.approach == pf.approach {
            (sl - f64::from(pl.entry_m)) - (sf - f64::from(pf.entry_m))
        } else if pl.exit == pf.exit {
            (sl - f64::from(pl.exit_m)) - (sf - f64::from(pf.exit_m))
        } else {
            return None;
        };
        Some(along - f64::from(VEHICLE_LENGTH_M))
    }
}

/// The "shield alone" policy of the `shield_full_throttle` baseline: it proposes the top of its bounds
/// ([`CONTRACT_BOUNDS`] by default, the learned actor's `A_MAX`) for every vehicle, every step, and 0 in padding
/// slots, so that whatever the vehicles are advised is the RSU's safety shield's doing (its substitutes,
/// deferrals and local-planning fallbacks).
///
/// It exists because the shield alone already avoids collisions and keeps traffic moving: a learned policy
/// run through the same shield is only worth its inference if it beats this baseline, not merely if it beats
/// the SUMO junctions or FCFS. Its bounds are the actor's, so the shield clamps and substitutes in the same
/// range as it does for the actor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FullThrottlePolicy {
    bounds: (f32, f32),
}

impl FullThrottlePolicy {
    /// A policy that proposes `bounds.1` with output bounds `bounds` (`a_min < a_max`, both finite).
    pub fn new(bounds: (f32, f32)) -> Self {
        Self { bounds }
    }
}

impl Default for FullThrottlePolicy {
    /// Within the contract's bounds: always proposes its `A_MAX`.
    fn default() -> Self {
        Self::new(CONTRACT_BOUNDS)
    }
}

impl<const N: usize, const E: usize> Policy<N, E> for FullThrottlePolicy {
    type Error = core::convert::Infallible;

    fn bounds(&self) -> (f32, f32) {
        self.bounds
    }

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [0.0; N];
        for a in out.iter_mut().take(graph.nodes().len()) {
            *a = self.bounds.1;
        }
        Ok(())
    }
}

/// One baseline's summary (the JSON rows of `baselines.json`).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct BaselineResult {
    /// Baseline name (`priority`, `allway_stop`, `traffic_light_actuated`, `fcfs`, …).
    pub name: String,
    /// Vehicles the scenario planned to depart within the duration (the offered demand; `None` where the
    /// demand is drawn by SUMO, and in files that do not record it).
    #[serde(default)]
    pub planned: Option<usize>,
    /// Completed trips (collided or unfinished vehicles excluded): the served demand.
    pub trips: usize,
    /// Served against offered demand, with the wait of the vehicles still queued to enter (`None` where the
    /// demand is drawn by SUMO, and in files that do not record it).
    #[serde(default)]
    pub served: Option<ServedDemand>,
    /// Mean travel time from the planned departure, s.
    pub mean_travel_time_s: Option<f64>,
    /// 95th percentile of the travel time (nearest rank), s.
    pub p95_travel_time_s: Option<f64>,
    /// Mean CO₂ per petrol trip, g.
    pub co2_per_petrol_trip_g: Option<f64>,
    /// Total petrol CO₂ mass over total petrol time in the network, g/s.
    pub mean_petrol_co2_g_s: Option<f64>,
    /// Total route length over total travel time (from planned departure) over all trips, m/s.
    pub mean_speed_mps: Option<f64>,
    /// `Δ_F`: mean petrol minus mean electric travel time, s.
    pub fairness_gap_s: Option<f64>,
    /// Collision events.
    pub collisions: usize,
    /// Total Poisson demand the baseline ran at, veh/h (`None` in files that do not record it: those ran the
    /// paper's 1200).
    #[serde(default)]
    pub demand_veh_h: Option<f64>,
    /// Simulated seconds (`None` in files that do not record it).
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// Experiment seed (`None` in files that do not record it).
    #[serde(default)]
    pub seed: Option<u64>,
}

impl BaselineResult {
    /// The summary of a run's tripinfo records (only arrived trips count) with `collisions` events.
    pub fn from_tripinfos(name: &str, infos: &[TripInfo], collisions: usize) -> Self {
        let arrived: Vec<&TripInfo> = infos.iter().filter(|t| t.arrived()).collect();
        let mut times: Vec<f64> = arrived.iter().map(|t| t.travel_time_s()).collect();
        times.sort_by(f64::total_cmp);
        let n = times.len();
        let p95_travel_time_s = (n > 0).then(|| times[((0.95 * n as f64).ceil() as usize).clamp(1, n) - 1]);
        let is_petrol = |t: &TripInfo| t.powertrain() == Some(Powertrain::Petrol);
        let per_trip = TripMetrics::of(
            arrived.iter().map(|t| (is_petrol(t), t.travel_time_s(), t.co2_mg.unwrap_or(0.0) / 1000.0)),
        );
        let petrol: Vec<&&TripInfo> = arrived.iter().filter(|t| is_petrol(t)).collect();
        let petrol_co2_g: f64 = petrol.iter().map(|t| t.co2_mg.unwrap_or(0.0) / 1000.0).sum();
        let petrol_time_s: f64 = petrol.iter().map(|t| t.duration_s).sum();
        let mean_petrol_co2_g_s = (petrol_time_s > 0.0).then(|| petrol_co2_g / petrol_time_s);
        let total_time: f64 = times.iter().sum();
        let mean_speed_mps =
            (total_time > 0.0).then(|| arrived.iter().map(|t| t.route_length_m).sum::<f64>() / total_time);
        Self {
            name: name.to_string(),
            trips: n,
            mean_travel_time_s: per_trip.mean_travel_time_s,
            p95_travel_time_s,
            co2_per_petrol_trip_g: per_trip.co2_per_petrol_trip_g,
            mean_petrol_co2_g_s,
            mean_speed_mps,
            fairness_gap_s: per_trip.fairness_gap_s,
            collisions,
            planned: None,
            served: None,
            demand_veh_h: None,
            duration_s: None,
            seed: None,
        }
    }

    /// The same summary with the run's settings and offered demand recorded: `spec`'s demand and duration,
    /// `seed`, and `planned` vehicles (empty for a demand drawn by SUMO: unknown).
    pub fn with_run(mut self, spec: &ScenarioSpec, seed: u64, planned: &[PlannedVehicle]) -> Self {
        let drawn_by_sumo = matches!(spec.demand, Demand::Poisson(p) if p.form == PoissonForm::SumoFlows);
        self.planned = (!drawn_by_sumo).then_some(planned.len());
        self.demand_veh_h = spec.demand_veh_h();
        self.duration_s = Some(spec.duration_s());
        self.seed = Some(seed);
        self
    }

    /// Served over offered demand: completed trips over planned vehicles (`None` when unknown or none planned).
    pub fn served(&self) -> Option<f64> {
        self.planned.filter(|&p| p > 0).map(|p| self.trips as f64 / p as f64)
    }
}

/// Runs `spec` with the centre junction under `control` in plain `sumo -c` (SUMO's own drivers, no TraCI) in
/// `work_dir`, and summarises its tripinfo and collision outputs.
pub fn run_sumo_baseline(
    control: JunctionControl,
    spec: &ScenarioSpec,
    seed: u64,
    work_dir: &Path,
) -> Result<BaselineResult, String> {
    let spec = spec.clone().with_junction(control);
    let files = scenario::write(&spec, seed, work_dir)?;
    let output = scenario::sumo_command()?
        .arg("-c")
        .arg(&files.config)
        // Vehicles still in the network at the end get a record too (arrival −1): with the arrived ones they are
        // the vehicles that entered, which the served demand needs.
        .arg("--tripinfo-output.write-unfinished")
        .arg("true")
        .arg("--log")
        .arg(work_dir.join("sumo.log"))
        .output()
        .map_err(|e| format!("starting sumo: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "sumo on {} failed ({}): {}",
            files.config.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    let infos = scenario::read_tripinfos(&files.tripinfo)?;
    let collisions = scenario::read_collisions(&files.collisions)?.len();
    let mut result =
        BaselineResult::from_tripinfos(control.name(), &infos, collisions).with_run(&spec, seed, &files.vehicles);
    if result.planned.is_some() {
        let entered: std::collections::HashSet<&str> = infos.iter().map(|t| t.id.as_str()).collect();
        let served = ServedDemand::at_end(
            files.end_s,
            files.vehicles.iter().map(|v| (v.depart_s(), entered.contains(v.id.as_str()))),
            result.trips,
        );
        // SUMO's own end-of-run counts must agree with what the trip records and the plan say.
        let stats = scenario::read_statistics(&files.statistics)?;
        if (stats.inserted, stats.waiting) != (served.departed, served.waiting_to_enter) {
            return Err(format!(
                "{}: SUMO counts {} vehicles inserted and {} waiting to enter, the trip records and the plan {} and {}",
                files.statistics.display(),
                stats.inserted,
                stats.waiting,
                served.departed,
                served.waiting_to_enter
            ));
        }
        result.served = Some(served);
    }
    Ok(result)
}

/// Runs the FCFS reservation baseline on `spec` through the RSU in the closed loop (shield on or off) in
/// `work_dir`. The policy's map is the committed one of the scenario (`<scenarios>/<name>/map.postcard`).
pub fn run_fcfs_baseline(
    spec: &ScenarioSpec,
    seed: u64,
    shield: bool,
    work_dir: &Path,
) -> Result<BaselineResult, String> {
    let map_file = spec.scenario.map(&spec.scenarios_dir);
    let bytes = std::fs::read(&map_file).map_err(|e| format!("{}: {e}", map_file.display()))?;
    let map = IntersectionMap::from_postcard(&bytes).map_err(|e| format!("{}: {e:?}", map_file.display()))?;
    let name = if shield { "fcfs" } else { "fcfs_no_shield" };
    run_rsu_baseline(name, spec, seed, shield, work_dir, FcfsPolicy::new(&map))
}

/// Runs the `shield_full_throttle` baseline ([`FullThrottlePolicy`] within [`CONTRACT_BOUNDS`], shield on) on
/// `spec` through the RSU in the closed loop in `work_dir`.
pub fn run_shield_full_throttle_baseline(
    spec: &ScenarioSpec,
    seed: u64,
    work_dir: &Path,
) -> Result<BaselineResult, String> {
    run_rsu_baseline("shield_full_throttle", spec, seed, true, work_dir, FullThrottlePolicy::default())
}

/// Runs `policy` on `spec` through the RSU in the closed loop and summarises the run as baseline `name`.
fn run_rsu_baseline<P: Policy<N_MAX, E_MAX>>(
    name: &str,
    spec: &ScenarioSpec,
    seed: u64,
    shield: bool,
    work_dir: &Path,
    policy: P,
) -> Result<BaselineResult, String> {
    let config = LoopConfig {
        spec: spec.clone(),
        seed,
        omega: 0.5,
        shield,
        work_dir: work_dir.to_path_buf(),
        gui: false,
        coupling: Coupling::Traci,
        // The RSU as deployed: its liveness fallback is part of it (a baseline that never starves a vehicle
        // is left alone by it).
        liveness: true,
    };
    let result = closed_loop::run(&config, policy)?;
    let infos = scenario::read_tripinfos(&result.tripinfo)?;
    // The loop ran the route file `scenario::write` made from exactly this plan.
    let planned = scenario::plan(spec, seed)?;
    let mut summary = BaselineResult::from_tripinfos(name, &infos, result.collisions).with_run(spec, seed, &planned);
    summary.served = summary.planned.is_some().then_some(result.served);
    Ok(summary)
}
