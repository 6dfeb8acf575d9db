//! The safety shield: the paper's sanity check before a manoeuvre is advertised (Sec. 4, after Klimke et al.).
//!
//! Every controlled vehicle is rolled forward over a short horizon under a constant (clamped) acceleration.
//! Two vehicles are in conflict when
//! - **conflict zone:** with a shared conflict point ahead, they would occupy it at overlapping times (a
//!   vehicle occupies a point from `radius` before its front reaches it until its rear is `radius` past it;
//!   the intervals must stay `time_margin` apart). At a crossing of angle θ, a body of width `W` overlaps the
//!   other lane for `W/2·(1/sin θ + 1/tan θ)` either side of the point along its path, which is `W/2` at a
//!   right angle and grows fast for shallow crossings, so the radius grows by the difference; or
//! - **headway:** a follower would come closer than `min_gap` to its leader's rear on a shared lane.
//!
//! Conflict zones are checked for every pair of vehicles whose paths have a conflict point, from the map, not
//! only for the graph's crossing edges: the graph ends a crossing relation once a rear is past the centre-line
//! point, but the zone, and the body, reach `radius` further (measured in SUMO: a left-turner standing with its
//! rear 1.3 m past the point of a 62° crossing is no longer linked to the crossing left-turner waiting at its
//! stop line, and a check of the graph's edges alone lets that one start into its tail). A pair of which one
//! is out of the zone constrains nothing.
//! Headways come from the graph's same-lane edges.
//!
//! The shield corrects rather than only vetoes. Vehicles are decided one at a time, the one furthest along
//! its path first (inside the junction before those still approaching it): each gets the policy's proposal
//! if that is safe, else the safe alternative closest to it (its reserve, hold speed, brake at
//! `fallback_decel / 2`, brake at `fallback_decel`, full throttle). "Safe" is judged against the vehicles
//! already decided (their chosen trajectories) and against the undecided ones following their *reserve*.
//!
//! **Recursive feasibility.** A vehicle's reserve is the continuation of what it was advised at the previous
//! check (the shield remembers each advised vehicle), or braking at `fallback_decel` for a vehicle it has not
//! advised before. The previous check left every advised pair safe, so if the vehicles did what they were
//! told, every vehicle's reserve is still safe with every other reserve, and each vehicle always has an
//! option: the plan of one check stays feasible at the next. (Assuming instead that every undecided vehicle
//! can still brake hard loses that, measured in SUMO at 2400 veh/h: a vehicle told to brake gently into the
//! junction can then no longer stop for a crossing one a few ticks later, both are handed to their planners
//! inside the junction, and they collide.)
//!
//! **Keep clear.** For a vehicle not yet through the box its path's conflict zones span, the safe options
//! that do not leave it stalled inside the box at the horizon's end come first (a box junction's rule: enter
//! only to get through, and once in, do not stop there unless the others leave no choice). Stalled is at
//! rest, or crawling or slowing at a speed that would not get it out within another horizon; a vehicle that
//! gains speed is getting out. A vehicle standing in another movement's zone blocks it for as long as it
//! stands; one that enters the first zone of its path and then stops for the next stands in the first. A crawl
//! counts as stalled because holding it never reaches the next zone within the horizon, so it would look safe
//! and not at rest: four vehicles crawling into each other's zones at 0.2–2 m/s block each other for good
//! (measured in SUMO at 2400 veh/h).
//!
//! **No safe option.** The continuation is only as exact as the vehicles' obedience and the horizon's end (a
//! follower's plan checked over 3 s is not checked at 3.1 s; the headway check also asks that the follower
//! could still stop behind its leader when the horizon ends). With no option safe over the whole horizon,
//! the one that stays safe longest is advised if it stays safe for `GRACE_STEPS` (1.5 s; the conflict is
//! re-planned at the coming checks, counted as deferred). Handing a vehicle to local planning is the last
//! resort, and never happens inside the junction: a vehicle that entered under the RSU's advice is not
//! protected by the right-of-way rules its own planner follows (measured in SUMO: two vehicles handed back
//! inside the junction collide); there it gets the option that stays safe longest whatever it is (counted as
//! held, which should never happen).
//!
//! A vehicle that plans locally (invalid output, or no option safe for the grace time before the junction)
//! has unknown future motion, bounded by braking at `fallback_decel` and accelerating at `fallback_accel` up
//! to the speed limit; a last check of every pair against those bounds sends the vehicles of a pair in
//! conflict within the grace time that are still outside the junction to local planning, repeated until no
//! further vehicle fails (at most `N` rounds). NaN or infinite proposals never pass. Nothing allocates; the
//! trajectories live in the shield (`3 × N × (steps + 1)` floats) and so does the memory of the last advice
//! (`N` entries).

use crate::graph::{DIVERGE_M, Graph, RelationKind, SharedLane, VEHICLE_LENGTH_M, Vehicle, shared_lane};
use crate::map::{ConflictKind, ConflictPoint, IntersectionMap};
use crate::message::LocalPlanningReason;

/// Prediction steps of the horizon (3 s at 0.1 s).
pub const HORIZON_STEPS: usize = 30;
/// Crossing angles below this are treated as this, radians (15°).
pub const MIN_CROSSING_ANGLE_RAD: f32 = 0.2618;
/// Safe alternatives tried after a failing proposal (the reserve and four fixed ones).
const ALTERNATIVES: usize = 5;
/// A conflict predicted this many steps ahead or later (1.5 s) leaves time to re-plan: the option that keeps
/// it furthest away is advised rather than handing the vehicle to local planning.
const GRACE_STEPS: usize = 15;
/// How far a remembered vehicle may be from where its advice would have taken it, m, for the advice to be
/// continued (further, the report is of another vehicle under a reused id, or of one that did not follow).
const CONTINUATION_TOLERANCE_M: f32 = 2.0;
/// Below this speed a vehicle gaining speed in the box is still crawling, m/s (see `stalls_in_the_box`).
const CRAWL_MPS: f32 = 1.0;

/// Shield parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShieldConfig {
    /// Prediction step, s.
    pub dt_s: f32,
    /// Half-extent of a conflict zone along each path at a right-angle crossing and at merges, m (lane width
    /// and then some); shallower crossings get more (see the module docs).
    pub conflict_radius_m: f32,
    /// Width of a vehicle's footprint, m, for the extent of shallow crossings.
    pub vehicle_width_m: f32,
    /// Minimum time between two vehicles' occupancy of one conflict zone, s.
    pub time_margin_s: f32,
    /// Minimum bumper-to-bumper gap on a shared lane, m.
    pub min_gap_m: f32,
    /// Braking every vehicle can be told, and the least a vehicle that plans locally may brake, m/s²
    /// (positive).
    pub fallback_decel_mps2: f32,
    /// The most a vehicle that plans locally may accelerate, m/s² (SUMO's default passenger car: 2.6).
    pub fallback_accel_mps2: f32,
    /// Speed limit, m/s: no advisory takes a vehicle above it within one period, and predictions cap there.
    pub max_speed_mps: f32,
    /// Decision period, s: how long one advisory acts before the next.
    pub period_s: f32,
    /// Acceleration bounds: proposals are clamped into them.
    pub a_min_mps2: f32,
    /// Upper acceleration bound.
    pub a_max_mps2: f32,
}

impl ShieldConfig {
    /// Defaults for a junction with this speed limit and action bounds.
    pub fn new(speed_limit_mps: f32, a_min_mps2: f32, a_max_mps2: f32) -> Self {
        Self {
            dt_s: 0.1,
            conflict_radius_m: 2.5,
            vehicle_width_m: 2.0,
            time_margin_s: 0.5,
            min_gap_m: 2.0,
            fallback_decel_mps2: 4.5,
            fallback_accel_mps2: 2.6,
            max_speed_mps: speed_limit_mps,
            period_s: 0.1,
            a_min_mps2,
            a_max_mps2,
        }
    }
}

impl ShieldConfig {
    /// Half-extent of the zone around a conflict point along either path, m (see the module docs).
    pub fn zone_radius_m(&self, point: &ConflictPoint) -> f32 {
        let base = self.conflict_radius_m;
        if point.kind == ConflictKind::Merge {
            // The bodies touch from `overlap` before the exit lane; after it the headway check also holds.
            return base.max(point.overlap_m);
        }
        // Below 15° the formula runs away; such a "crossing" is a merge in all but name.
        let theta = point.angle_rad.clamp(MIN_CROSSING_ANGLE_RAD, core::f32::consts::FRAC_PI_2);
        let overlap = 0.5 * self.vehicle_width_m * (1.0 / libm::sinf(theta) + 1.0 / libm::tanf(theta));
        base + (overlap - 0.5 * self.vehicle_width_m).max(0.0)
    }
}

/// The shield's verdict for one vehicle slot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Verdict {
    /// Advertise this (clamped) acceleration.
    Advise(f32),
    /// Tell the vehicle to plan locally.
    LocalPlanning(LocalPlanningReason),
}

/// Predicted front positions of one vehicle.
type Trajectory = [f32; HORIZON_STEPS + 1];

/// What the shield assumes of a vehicle's motion: `(slowest, fastest)` trajectories, equal when known.
type Motion<'a> = (&'a Trajectory, &'a Trajectory);

/// What the shield advised one vehicle at its last check.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Advice {
    id: u32,
    path: u8,
    accel_mps2: f32,
    /// Where the advice takes the front one step later, m.
    next_s_m: f32,
}

/// The shield, with its memory of the last advice for `N` vehicles.
pub struct Shield<const N: usize> {
    config: ShieldConfig,
    /// The advice of the last check, `remembered` entries.
    last: [Advice; N],
    remembered: usize,
    /// Alternatives the last check advised instead of a failing proposal (not counting `held`).
    substituted: usize,
    /// Vehicles inside the junction the last check found no option for that stays safe `GRACE_STEPS`.
    held: usize,
    /// Vehicles the last check advised an option that stays safe `GRACE_STEPS` but not the whole horizon.
    deferred: usize,
}

/// One check's predictions for `N` slots: scratch of a single [`Shield::check`], rebuilt from the graph by
/// each, so it lives on that call's stack (11.7 KiB at `N = 32`) rather than in the shield. The actor's
/// activations are gone by the time the shield runs, so the two take turns with one stretch of stack
/// instead of adding up in static RAM.
struct Predictions<const N: usize> {
    /// The advised trajectory of each decided vehicle; before that, its reserve.
    chosen: [Trajectory; N],
    /// Braking at `fallback_decel`: a new vehicle's reserve, a local planner's slowest.
    brake: [Trajectory; N],
    /// Accelerating at `fallback_accel`: a local planner's fastest.
    surge: [Trajectory; N],
    /// The acceleration of each slot's reserve.
    reserve: [f32; N],
}

impl<const N: usize> Predictions<N> {
    const fn new() -> Self {
        Self {
            chosen: [[0.0; HORIZON_STEPS + 1]; N],
            brake: [[0.0; HORIZON_STEPS + 1]; N],
            surge: [[0.0; HORIZON_STEPS + 1]; N],
            reserve: [0.0; N],
        }
    }

    /// What the shield assumes of a slot at `stage`.
    fn motion(&self, slot: usize, stage: Stage) -> Motion<'_> {
        match stage {
            // `chosen` holds the advice once decided and the reserve before.
            Stage::Advised | Stage::Undecided => (&self.chosen[slot], &self.chosen[slot]),
            Stage::Local => (&self.brake[slot], &self.surge[slot]),
        }
    }
}

/// How far the shield has got with one slot.
#[derive(Clone, Copy, PartialEq)]
enum Stage {
    /// Not decided yet: assumed to follow its reserve.
    Undecided,
    /// Advised `chosen`.
    Advised,
    /// Plans locally: anything between `brake` and `surge`.
    Local,
}

impl<const N: usize> Shield<N> {
    /// A shield with `config`.
    pub fn new(config: ShieldConfig) -> Self {
        Self {
            config,
            last: [Advice { id: 0, path: 0, accel_mps2: 0.0, next_s_m: 0.0 }; N],
            remembered: 0,
            substituted: 0,
            held: 0,
            deferred: 0,
        }
    }

    /// Its configuration.
    pub fn config(&self) -> &ShieldConfig {
        &self.config
    }

    /// How many vehicles the last [`Shield::check`] advised a safe alternative instead of the proposal.
    pub fn substituted(&self) -> usize {
        self.substituted
    }

    /// How many vehicles inside the junction the last [`Shield::check`] found no option for that stays safe
    /// for `GRACE_STEPS` and advised the one that stays safe longest (rather than handing them to local
    /// planning there).
    pub fn held_in_junction(&self) -> usize {
        self.held
    }

    /// How many vehicles the last [`Shield::check`] advised an option that is safe for `GRACE_STEPS` but not
    /// over the whole horizon, there being none that is (the conflict is left to the coming checks).
    pub fn deferred(&self) -> usize {
        self.deferred
    }

    /// The acceleration the last check advised `vehicle`, if it may be continued from where it is now.
    fn remembered_advice(&self, vehicle: &Vehicle) -> Option<f32> {
        self.last[..self.remembered]
            .iter()
            .find(|a| a.id == vehicle.id)
            .filter(|a| a.path == vehicle.path && (a.next_s_m - vehicle.s_m).abs() <= CONTINUATION_TOLERANCE_M)
            .map(|a| a.accel_mps2)
    }

    /// The box the conflict zones of `path` span, `(first, last)` along it (empty if it has none).
    fn box_span(&self, map: &IntersectionMap, path: u8) -> (f32, f32) {
        let (mut first, mut last) = (f32::INFINITY, f32::NEG_INFINITY);
        for point in (0..map.path_count() as u8).filter_map(|other| map.conflict_point(path, other)) {
            let s = if point.path_a == path { point.s_a_m } else { point.s_b_m };
            let radius = self.zone_radius_m(point);
            (first, last) = (first.min(s - radius), last.max(s + radius));
        }
        (first, last)
    }

    /// Whether a vehicle not yet through its path's box `(first, last)` ([`Shield::box_span`]) would, on
    /// `trajectory`, be left in it when the horizon ends without the motion to get out: at rest, or holding
    /// or losing speed (or gaining it below [`CRAWL_MPS`]) at a speed that would not take its rear past the
    /// box within another horizon. A vehicle that enters only zone A and then stops for zone B stands in A;
    /// one that crawls in stands there too once its way is blocked: four vehicles crawling 3.5–6 m in at
    /// 0.2–2 m/s, each into another's zone, block each other for good (measured in SUMO).
    fn stalls_in_the_box(&self, vehicle: &Vehicle, (first, last): (f32, f32), trajectory: &Trajectory) -> bool {
        if vehicle.s_m - VEHICLE_LENGTH_M >= last {
            return false; // through the box (or no zones): nothing to keep clear of
        }
        // Judged where the horizon ends; one that would stall later is judged again when it gets closer (a
        // harder braking then still stops in half the distance). Judging it now would refuse every gentle
        // braking far out.
        let end = trajectory[HORIZON_STEPS];
        if end <= first || end - VEHICLE_LENGTH_M >= last {
            return false;
        }
        let dt = self.config.dt_s;
        let (start_mps, end_mps) = ((trajectory[1] - trajectory[0]) / dt, (end - trajectory[HORIZON_STEPS - 1]) / dt);
        let getting_going = end_mps > start_mps && end_mps >= CRAWL_MPS;
        !getting_going && end_mps * HORIZON_STEPS as f32 * dt < last + VEHICLE_LENGTH_M - end
    }

    fn roll(&self, v: &Vehicle, accel: f32, out: &mut Trajectory) {
        let (dt, cap) = (self.config.dt_s, self.config.max_speed_mps);
        let (mut s, mut speed) = (v.s_m, v.speed_mps);
        out[0] = s;
        for slot in out.iter_mut().skip(1) {
            let next = (speed + accel * dt).clamp(0.0, cap);
            s += 0.5 * (speed + next) * dt; // ballistic, as the simulator integrates
            speed = next;
            *slot = s;
        }
    }

    /// `accel` clamped into the bounds, and so that one period does not take a vehicle at `speed_mps` above the
    /// speed limit (a vehicle already above it is told to slow down, as hard as `a_min` allows).
    fn clamp(&self, accel: f32, speed_mps: f32) -> f32 {
        let to_limit = (self.config.max_speed_mps - speed_mps) / self.config.period_s;
        accel.min(to_limit).clamp(self.config.a_min_mps2, self.config.a_max_mps2)
    }

    /// Only clamps `proposed` into the bounds (non-finite values become local planning), for the slots of
    /// `graph`; the rest are over capacity. What the RSU advertises with the shield switched off.
    pub fn clamp_only<const E: usize>(&self, graph: &Graph<N, E>, proposed: &[f32; N], verdicts: &mut [Verdict; N]) {
        let nodes = graph.nodes();
        for (slot, (verdict, &a)) in verdicts.iter_mut().zip(proposed.iter()).enumerate() {
            *verdict = if slot >= nodes.len() {
                Verdict::LocalPlanning(LocalPlanningReason::OverCapacity)
            } else if a.is_finite() {
                Verdict::Advise(self.clamp(a, nodes[slot].vehicle.speed_mps))
            } else {
                Verdict::LocalPlanning(LocalPlanningReason::InvalidPolicyOutput)
            };
        }
    }

    /// Checks `proposed` accelerations for the vehicles of `graph`, writing one verdict per node slot: the
    /// proposal, a safe alternative, or local planning (see the module docs).
    ///
    /// # Example
    ///
    /// Vehicle 1 follows vehicle 2 on path 1 with a 3 m gap, both at 10 m/s; vehicle 3 comes the other way on
    /// path 7. The leader's proposal is safe and passes; the follower's full throttle would close the gap, so
    /// it is told to hold its speed instead; vehicle 3's NaN becomes local planning.
    ///
    /// ```
    /// use rsu_runtime::graph::{Graph, GraphError, VEHICLE_LENGTH_M, Vehicle};
    /// use rsu_runtime::map::{IntersectionMap, paper_paths};
    /// use rsu_runtime::message::{LocalPlanningReason, Powertrain};
    /// use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
    ///
    /// # fn main() -> Result<(), GraphError> {
    /// let map = IntersectionMap::paper();
    /// let petrol = Powertrain::Petrol;
    /// let vehicle = |id, path: u8, s_m| {
    ///     let (xy_m, heading_rad) = paper_paths()[path as usize].pose_at(s_m);
    ///     Vehicle { id, path, s_m, xy_m, heading_rad, speed_mps: 10.0, accel_mps2: 0.0, powertrain: petrol }
    /// };
    /// let follower_s_m = 50.0 - VEHICLE_LENGTH_M - 3.0;
    /// let vehicles = [vehicle(1, 1, follower_s_m), vehicle(2, 1, 50.0), vehicle(3, 7, 30.0)];
    /// let mut graph: Graph<4, 12> = Graph::new();
    /// graph.build(&map, &vehicles, 0.5)?;
    ///
    /// let mut shield = Shield::<4>::new(ShieldConfig::new(map.speed_limit_mps(), -5.0, 5.0));
    /// let mut verdicts = [Verdict::Advise(0.0); 4];
    /// shield.check(&map, &graph, &[5.0, 1.0, f32::NAN, 0.0], &mut verdicts);
    /// assert_eq!(
    ///     verdicts,
    ///     [
    ///         Verdict::Advise(0.0),
    ///         Verdict::Advise(1.0),
    ///         Verdict::LocalPlanning(LocalPlanningReason::InvalidPolicyOutput),
    ///         Verdict::LocalPlanning(LocalPlanningReason::OverCapacity), // a padding slot
    ///     ]
    /// );
    /// assert_eq!(shield.substituted(), 1);
    /// # Ok(())
    /// # }
    /// ```
    // Never inlined: its frame holds the predictions (11.7 KiB at N = 32); inlined into a caller's frame, that
    // space would stay reserved while the actor runs below it instead of taking turns with the actor's.
    #[inline(never)]
    pub fn check<const E: usize>(
        &mut self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        proposed: &[f32; N],
        verdicts: &mut [Verdict; N],
    ) {
        let nodes = graph.nodes();
        self.clamp_only(graph, proposed, verdicts);
        self.substituted = 0;
        self.held = 0;
        let mut p = Predictions::<N>::new();
        let mut stage = [Stage::Local; N];
        let mut order = [0u8; N];
        let mut progress = [0.0f32; N];
        let mut inside = [false; N];
        let mut deferred = [false; N];
        for (slot, node) in nodes.iter().enumerate() {
            let vehicle = &node.vehicle;
            let mut trajectory = [0.0; HORIZON_STEPS + 1];
            self.roll(vehicle, -self.config.fallback_decel_mps2, &mut trajectory);
            p.brake[slot] = trajectory;
            self.roll(vehicle, self.config.fallback_accel_mps2, &mut trajectory);
            p.surge[slot] = trajectory;
            p.reserve[slot] = match self.remembered_advice(vehicle) {
                Some(accel) => self.clamp(accel, vehicle.speed_mps),
                None => self.clamp(-self.config.fallback_decel_mps2, vehicle.speed_mps),
            };
            self.roll(vehicle, p.reserve[slot], &mut trajectory);
            p.chosen[slot] = trajectory;
            if matches!(verdicts[slot], Verdict::Advise(_)) {
                stage[slot] = Stage::Undecided;
            }
            let (entry, exit) = map.path(vehicle.path).map_or((0.0, 0.0), |p| (p.entry_m, p.exit_m));
            progress[slot] = vehicle.s_m - entry;
            // Until its rear is out on the exit lane.
            inside[slot] = progress[slot] >= 0.0 && vehicle.s_m - VEHICLE_LENGTH_M < exit;
            // Insertion sort by progress, furthest first (N is small; no allocation).
            let mut k = slot;
            while k > 0 && progress[order[k - 1] as usize] < progress[slot] {
                order[k] = order[k - 1];
                k -= 1;
            }
            order[k] = slot as u8;
        }
        for &slot in &order[..nodes.len()] {
            let slot = slot as usize;
            let Verdict::Advise(proposal) = verdicts[slot] else { continue };
            let vehicle = &nodes[slot].vehicle;
            let mut candidates = [proposal; ALTERNATIVES + 1];
            let alternatives = [
                p.reserve[slot],
                0.0,
                -0.5 * self.config.fallback_decel_mps2,
                -self.config.fallback_decel_mps2,
                self.config.a_max_mps2,
            ];
            for (c, &a) in candidates[1..].iter_mut().zip(alternatives.iter()) {
                *c = self.clamp(a, vehicle.speed_mps);
            }
            // The alternatives closest to what the policy wanted first; of two as close, the lower acceleration.
            candidates[1..]
                .sort_unstable_by(|a, b| (a - proposal).abs().total_cmp(&(b - proposal).abs()).then(a.total_cmp(b)));
            // First a safe option that keeps clear of the zones ahead, then any safe option, then the one that
            // stays safe the longest.
            let mut choice = None;
            let mut fallback = None;
            let mut longest: Option<(usize, usize, f32, Trajectory)> = None;
            let span = self.box_span(map, vehicle.path);
            for (k, &accel) in candidates.iter().enumerate() {
                let mut trajectory = [0.0; HORIZON_STEPS + 1];
                self.roll(vehicle, accel, &mut trajectory);
                match self.first_violation(map, graph, &p, slot, &trajectory, &stage) {
                    None if !self.stalls_in_the_box(vehicle, span, &trajectory) => {
                        choice = Some((k, accel, trajectory));
                        break;
                    }
                    None => fallback = fallback.or(Some((k, accel, trajectory))),
                    Some(step) if longest.is_none_or(|(best, ..)| step > best) => {
                        longest = Some((step, k, accel, trajectory));
                    }
                    Some(_) => {}
                }
            }
            // A conflict that far ahead is re-planned at the coming checks; one closer, inside the junction,
            // is still better met with the RSU's advice than with a planner that does not know of it.
            let safe = choice.or(fallback);
            let longest = longest.filter(|&(step, ..)| safe.is_none() && (step >= GRACE_STEPS || inside[slot]));
            self.held += usize::from(longest.is_some_and(|(step, ..)| step < GRACE_STEPS));
            deferred[slot] = longest.is_some_and(|(step, ..)| step >= GRACE_STEPS);
            let verdict = match safe.or(longest.map(|(_, k, a, t)| (k, a, t))) {
                Some((k, accel, trajectory)) => {
                    p.chosen[slot] = trajectory;
                    self.substituted += usize::from(k > 0);
                    Verdict::Advise(accel)
                }
                None => Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected),
            };
            stage[slot] = if matches!(verdict, Verdict::Advise(_)) { Stage::Advised } else { Stage::Local };
            verdicts[slot] = verdict;
        }
        self.settle(map, graph, &p, &inside, &mut stage, &mut deferred, verdicts);
        self.deferred = deferred.iter().zip(stage.iter()).filter(|&(&d, &s)| d && s == Stage::Advised).count();
        self.remember(graph, &p, verdicts);
    }

    /// Keeps this check's advice for the next one.
    fn remember<const E: usize>(&mut self, graph: &Graph<N, E>, p: &Predictions<N>, verdicts: &[Verdict; N]) {
        self.remembered = 0;
        for (slot, node) in graph.nodes().iter().enumerate() {
            if let Verdict::Advise(accel_mps2) = verdicts[slot] {
                let vehicle = &node.vehicle;
                self.last[self.remembered] =
                    Advice { id: vehicle.id, path: vehicle.path, accel_mps2, next_s_m: p.chosen[slot][1] };
                self.remembered += 1;
            }
        }
    }

    /// The final check of every pair with what is now decided: the vehicles of a failing pair that are still
    /// outside the junction plan locally (those inside keep their advice, the better of two evils). Each round
    /// can only move vehicles from advised to local, so N + 1 rounds reach the fixed point.
    #[expect(clippy::too_many_arguments, reason = "one check's state, passed down rather than kept in the shield")]
    fn settle<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        p: &Predictions<N>,
        inside: &[bool; N],
        stage: &mut [Stage; N],
        deferred: &mut [bool; N],
        verdicts: &mut [Verdict; N],
    ) {
        let n = graph.nodes().len();
        for _ in 0..=n {
            let mut changed = false;
            // Every pair with a conflict point (see `first_violation`), each once; then the same-lane edges.
            for (a, b) in (0..n).flat_map(|a| (a + 1..n).map(move |b| (a, b))) {
                if stage[a] != Stage::Advised && stage[b] != Stage::Advised {
                    continue;
                }
                let violation =
                    self.crossing_violation(map, graph, (a, p.motion(a, stage[a])), (b, p.motion(b, stage[b])));
                changed |= settle_pair(violation, [a, b], inside, stage, deferred, verdicts);
            }
            for e in graph.edges() {
                let (src, dst) = (e.source as usize, e.target as usize);
                if e.relation.kind() != RelationKind::SameLane || stage[dst] != Stage::Advised {
                    continue;
                }
                let violation =
                    self.headway_violation(map, graph, (src, p.motion(src, stage[src])), dst, &p.chosen[dst]);
                changed |= settle_pair(violation, [src, dst], inside, stage, deferred, verdicts);
            }
            if !changed {
                break;
            }
        }
    }

    /// Half-extent of the zone around a conflict point along either path, m.
    pub fn zone_radius_m(&self, point: &ConflictPoint) -> f32 {
        self.config.zone_radius_m(point)
    }

    /// The first step at which `slot` following `trajectory` would be unsafe with a neighbour as it stands
    /// (`None`: safe with all of them; `HORIZON_STEPS + 1`: only past the horizon).
    fn first_violation<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        p: &Predictions<N>,
        slot: usize,
        trajectory: &Trajectory,
        stage: &[Stage; N],
    ) -> Option<usize> {
        let own: Motion<'_> = (trajectory, trajectory);
        // Crossings: every other vehicle whose path has a conflict point with this one's, not only the graph's
        // crossing edges. The graph ends a crossing relation once a rear is past the centre-line point, but at
        // a shallow crossing the bodies overlap for a zone radius beyond it (measured in SUMO: a vehicle held at
        // rest 1 m past such a point is hit by one let go on the other path when only the edges are checked);
        // `occupancy` already ends a vehicle's occupancy where its zone ends.
        let crossings = (0..graph.nodes().len()).filter(|&other| other != slot).filter_map(|other| {
            self.crossing_violation(map, graph, (slot, own), (other, p.motion(other, stage[other])))
        });
        let lanes = graph.edges().iter().filter_map(|e| {
            let (src, dst) = (e.source as usize, e.target as usize);
            match e.relation.kind() {
                RelationKind::Crossing => None,
                RelationKind::SameLane if dst == slot => {
                    self.headway_violation(map, graph, (src, p.motion(src, stage[src])), slot, trajectory)
                }
                // A follower that plans locally keeps its own gap (the vehicle's planner follows its leader).
                RelationKind::SameLane if src == slot && stage[dst] != Stage::Local => {
                    let (follower, _) = p.motion(dst, stage[dst]);
                    self.headway_violation(map, graph, (slot, own), dst, follower)
                }
                _ => None,
            }
        });
        crossings.chain(lanes).min()
    }

    /// The steps at which a vehicle moving somewhere between `slowest` and `fastest` may occupy the zone
    /// around `point_m`: `(first, last)`, if any. Trajectories never go backwards, so this is the interval from
    /// the fastest reaching the zone to the slowest leaving it.
    fn occupancy(&self, (slowest, fastest): Motion<'_>, point_m: f32, radius_m: f32) -> Option<(usize, usize)> {
        let (from, to) = (point_m - radius_m, point_m + VEHICLE_LENGTH_M + radius_m);
        let first = fastest.iter().position(|&s| s >= from)?;
        let last = slowest.iter().rposition(|&s| s <= to)?;
        (first <= last).then_some((first, last))
    }

    /// The step from which two vehicles' occupancy of their conflict zone comes within `time_margin` of
    /// each other, if it does.
    fn crossing_violation<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        (a, motion_a): (usize, Motion<'_>),
        (b, motion_b): (usize, Motion<'_>),
    ) -> Option<usize> {
        let (va, vb) = (&graph.nodes()[a].vehicle, &graph.nodes()[b].vehicle);
        let point = map.conflict_point(va.path, vb.path)?;
        let (sa, sb) = if point.path_a == va.path { (point.s_a_m, point.s_b_m) } else { (point.s_b_m, point.s_a_m) };
        let radius = self.zone_radius_m(point);
        let ia = self.occupancy(motion_a, sa, radius)?;
        let ib = self.occupancy(motion_b, sb, radius)?;
        let margin = libm::ceilf(self.config.time_margin_s / self.config.dt_s) as usize;
        // Disjoint with the margin on either side is safe; else the later arrival is where it goes wrong.
        let disjoint = ia.1 + margin < ib.0 || ib.1 + margin < ia.0;
        (!disjoint).then(|| ia.0.max(ib.0).saturating_sub(margin))
    }

    /// The first step at which `follower` on `follower_t` comes closer than `min_gap` to `leader` (slowest case
    /// of its motion), if any (`HORIZON_STEPS + 1`: it could no longer stop behind it after the horizon).
    fn headway_violation<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        (leader, (leader_t, _)): (usize, Motion<'_>),
        follower: usize,
        follower_t: &Trajectory,
    ) -> Option<usize> {
        let (vl, vf) = (&graph.nodes()[leader].vehicle, &graph.nodes()[follower].vehicle);
        let pl = map.path(vl.path)?;
        let SharedLane { offset_leader_m: offset_l, offset_follower_m: offset_f, approach_only } =
            shared_lane(map, vl, vf)?;
        // From the first step on: no advice changes the present.
        for (step, (&sl, &sf)) in leader_t.iter().zip(follower_t.iter()).enumerate().skip(1) {
            if approach_only && sl - VEHICLE_LENGTH_M >= pl.entry_m + DIVERGE_M {
                return None; // the leader has turned off the shared approach lane
            }
            let gap = (sl - offset_l - VEHICLE_LENGTH_M) - (sf - offset_f);
            if gap < self.config.min_gap_m {
                return Some(step);
            }
        }
        // Past the horizon: the follower must still be able to stop behind the leader should both brake at
        // `fallback_decel` from where the horizon ends. Without it, a plan could keep the gap for 3 s but not
        // for 3.1, and the next check would find the continuation unsafe with nothing left to do about it.
        let end_speed = |t: &Trajectory| (t[HORIZON_STEPS] - t[HORIZON_STEPS - 1]) / self.config.dt_s;
        let stopping = |v: f32| v * v / (2.0 * self.config.fallback_decel_mps2);
        let (sl, sf) = (leader_t[HORIZON_STEPS], follower_t[HORIZON_STEPS]);
        let gap = (sl - offset_l - VEHICLE_LENGTH_M) - (sf - offset_f);
        let stoppable = gap + stopping(end_speed(leader_t)) - stopping(end_speed(follower_t)) >= self.config.min_gap_m;
        (!stoppable).then_some(HORIZON_STEPS + 1)
    }
}

/// `settle`'s handling of one checked pair: a conflict marks both deferred, one within the grace time sends
/// the advised vehicles of the pair that are outside the junction to local planning. Whether any changed.
fn settle_pair<const N: usize>(
    violation: Option<usize>,
    pair: [usize; 2],
    inside: &[bool; N],
    stage: &mut [Stage; N],
    deferred: &mut [bool; N],
    verdicts: &mut [Verdict; N],
) -> bool {
    // As when deciding: a conflict far enough ahead is left to the coming checks.
    if violation.is_some() {
        pair.iter().for_each(|&s| deferred[s] = true);
    }
    let mut changed = false;
    if violation.is_some_and(|step| step < GRACE_STEPS) {
        for s in pair {
            if stage[s] == Stage::Advised && !inside[s] {
                stage[s] = Stage::Local;
                verdicts[s] = Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected);
                changed = true;
            }
        }
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Powertrain;
    use core::f32::consts::{FRAC_PI_2, PI};

    type G = Graph<8, 56>;

    fn vehicle(id: u32, path: u8, s_m: f32, speed: f32) -> Vehicle {
        Vehicle {
            id,
            path,
            s_m,
            xy_m: [0.0, 0.0],
            heading_rad: if path == 1 { FRAC_PI_2 } else { PI },
            speed_mps: speed,
            accel_mps2: 0.0,
            powertrain: Powertrain::Petrol,
        }
    }

    /// Vehicles 1, 2, … from `(path, fraction of the path's length, speed)`.
    fn scene_vehicles(map: &IntersectionMap, specs: &[(u8, f32, f32)]) -> heapless::Vec<Vehicle, 8> {
        specs
            .iter()
            .enumerate()
            .map(|(i, &(path, at, speed))| vehicle(i as u32 + 1, path, at * map.path(path).unwrap().length_m, speed))
            .collect()
    }

    fn shield() -> Shield<8> {
        Shield::new(ShieldConfig::new(13.89, -5.0, 5.0))
    }

    #[test]
    fn zone_radius_grows_as_the_crossing_gets_shallower() {
        let sh = shield();
        let base = sh.config().conflict_radius_m;
        let point = |kind, angle_rad, overlap_m| ConflictPoint {
            path_a: 0,
            path_b: 1,
            s_a_m: 0.0,
            s_b_m: 0.0,
            kind,
            angle_rad,
            overlap_m,
        };
        assert!((sh.zone_radius_m(&point(ConflictKind::Crossing, FRAC_PI_2, 0.0)) - base).abs() < 1e-5);
        // A merge's zone reaches back as far as the bodies touch, and never less than the base.
        assert_eq!(sh.zone_radius_m(&point(ConflictKind::Merge, 0.0, 0.0)), base);
        assert_eq!(sh.zone_radius_m(&point(ConflictKind::Merge, 0.0, 6.3)), 6.3);
        let at = |deg: f32| sh.zone_radius_m(&point(ConflictKind::Crossing, deg.to_radians(), 0.0));
        // W = 2 m: 1/sin 47.8° + 1/tan 47.8° − 1 = 1.258 m more than at a right angle.
        assert!((at(47.8) - (base + 1.258)).abs() < 0.01, "{}", at(47.8));
        assert!(at(30.0) > at(47.8) && at(47.8) > at(73.1) && at(73.1) > base);
        // Below 15° the extent stops growing instead of diverging.
        assert_eq!(at(5.0), at(15.0));
        assert!(at(0.0).is_finite());
    }

    /// A vehicle standing 3.2 m before a crossing point blocks the point at a shallow crossing (47.8°, the
    /// paper map's straight × left), where its body already overlaps the other lane, but not at a right angle:
    /// the moving vehicle is told to brake (it can stop in time) rather than left to its own planner.
    #[test]
    fn a_standing_vehicle_near_a_shallow_crossing_blocks_it() {
        let map = IntersectionMap::paper();
        let point = map.conflict_point(1, 5).unwrap();
        assert_eq!(point.kind, ConflictKind::Crossing);
        assert!((point.angle_rad.to_degrees() - 47.8).abs() < 0.5);
        let check = |waiting_path: u8, moving_path: u8| {
            let (s_wait, s_move) = map.conflict(waiting_path, moving_path).unwrap();
            let vs = [vehicle(1, waiting_path, s_wait - 3.2, 0.0), vehicle(2, moving_path, s_move - 12.0, 8.0)];
            let mut g = G::new();
            g.build(&map, &vs, 0.5).unwrap();
            let mut verdicts = [Verdict::Advise(0.0); 8];
            shield().check(&map, &g, &[0.0; 8], &mut verdicts);
            verdicts
        };
        let shallow = check(5, 1);
        // Standing in the box with its way clear, the waiting vehicle is told to drive on (keep clear); it
        // still blocks the point for longer than the moving one can wait to decide.
        assert_eq!(shallow[0], Verdict::Advise(5.0));
        assert_eq!(shallow[1], Verdict::Advise(-4.5));
        // At the right angle driving on would take it into the moving vehicle's way: it waits.
        let right_angle = check(4, 1);
        assert_eq!(right_angle[0], Verdict::Advise(0.0));
        assert_eq!(right_angle[1], Verdict::Advise(0.0));
    }

    #[test]
    fn simultaneous_arrival_at_a_crossing_is_rejected() {
        let map = IntersectionMap::paper();
        let (sa, sb) = map.conflict(1, 4).unwrap();
        // Both 10 m before the crossing at 10 m/s: they would meet there in 1 s.
        let vs = [vehicle(1, 1, sa - 10.0, 10.0), vehicle(2, 4, sb - 10.0, 10.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        shield().check(&map, &g, &[0.0; 8], &mut verdicts);
        assert_eq!(verdicts[0], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
        assert_eq!(verdicts[1], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
    }

    #[test]
    fn a_yielding_manoeuvre_passes() {
        let map = IntersectionMap::paper();
        let (sa, sb) = map.conflict(1, 4).unwrap();
        // Vehicle 1 is through the zone in under a second; vehicle 2 is 40 m away and brakes.
        let vs = [vehicle(1, 1, sa - 1.0, 12.0), vehicle(2, 4, sb - 40.0, 8.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = 2.0;
        proposed[1] = -3.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::Advise(2.0));
        assert_eq!(verdicts[1], Verdict::Advise(-3.0));
    }

    #[test]
    fn tailgating_is_corrected_by_braking() {
        let map = IntersectionMap::paper();
        // Leader brakes hard 8 m ahead, follower accelerates.
        let vs = [vehicle(1, 1, 80.0, 10.0), vehicle(2, 1, 72.0, 10.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = -5.0;
        proposed[1] = 3.0;
        let mut sh = shield();
        sh.check(&map, &g, &proposed, &mut verdicts);
        // The leader, decided first, may not brake harder than its follower can (−5 against −4.5 would close
        // the 3 m gap below 2 m); the follower may not accelerate into it. Both brake at −4.5 instead.
        assert_eq!(&verdicts[..2], &[Verdict::Advise(-4.5), Verdict::Advise(-4.5)]);
        assert_eq!(sh.substituted(), 2);
        // With the leader cruising and the follower holding back, both pass.
        proposed[0] = 0.0;
        proposed[1] = -1.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(&verdicts[..2], &[Verdict::Advise(0.0), Verdict::Advise(-1.0)]);
    }

    #[test]
    fn non_finite_and_out_of_range_outputs_never_leave() {
        let map = IntersectionMap::paper();
        let vs = [vehicle(1, 1, 20.0, 5.0), vehicle(2, 7, 20.0, 5.0), vehicle(3, 10, 20.0, 5.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = f32::NAN;
        proposed[1] = f32::INFINITY;
        proposed[2] = 40.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::LocalPlanning(LocalPlanningReason::InvalidPolicyOutput));
        assert_eq!(verdicts[1], Verdict::LocalPlanning(LocalPlanningReason::InvalidPolicyOutput));
        assert_eq!(verdicts[2], Verdict::Advise(5.0));
        assert!(verdicts[3..].iter().all(|v| matches!(v, Verdict::LocalPlanning(_))));
    }

    #[test]
    fn advice_never_exceeds_the_speed_limit() {
        let map = IntersectionMap::paper();
        let vs = [vehicle(1, 1, 20.0, 13.5), vehicle(2, 7, 20.0, 16.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = 5.0;
        proposed[1] = 1.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        // 13.5 m/s may gain at most 0.39 m/s in 0.1 s; 16 m/s must come down towards 13.89.
        assert!(matches!(verdicts[0], Verdict::Advise(a) if (a - 3.9).abs() < 1e-4), "{:?}", verdicts[0]);
        assert_eq!(verdicts[1], Verdict::Advise(-5.0));
    }

    #[test]
    fn fallback_vehicles_constrain_the_others() {
        let map = IntersectionMap::paper();
        let (sa, sb) = map.conflict(1, 4).unwrap();
        // Vehicle 1 has no valid output and is 5 m before the crossing; vehicle 2 proposes to rush in.
        let vs = [vehicle(1, 1, sa - 5.0, 10.0), vehicle(2, 4, sb - 12.0, 10.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = f32::NAN;
        proposed[1] = 3.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[1], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
    }

    /// The shield's output passes the shield unchanged: what it advises is exactly what it would accept, on
    /// random busy scenes of the paper map with random proposals (local planners stay local). The second
    /// check is by a fresh shield: the first one now remembers its advice and so assumes other reserves (its
    /// advice instead of hard braking), a different question with possibly a better answer (measured: braking
    /// to rest in the box against a crossing vehicle's assumed hard braking, holding speed once it is known to
    /// accelerate through).
    #[test]
    fn advice_passes_the_shield_again_unchanged() {
        use proptest::prelude::*;
        use proptest::test_runner::{Config, TestRunner};
        let map = IntersectionMap::paper();
        let paths = map.path_count() as u8;
        let vehicle_strategy = (0..paths, 0.0f32..1.0, 0.0f32..14.0);
        let scene = (proptest::collection::vec(vehicle_strategy, 1..=8), proptest::collection::vec(-8.0f32..8.0, 8));
        let mut runner = TestRunner::new(Config { cases: 400, ..Config::default() });
        runner
            .run(&scene, |(specs, accels)| {
                let vs = scene_vehicles(&map, &specs);
                let mut g = G::new();
                if g.build(&map, &vs, 0.5).is_err() {
                    return Ok(()); // vehicles on top of each other: not a scene
                }
                let mut proposed = [0.0; 8];
                proposed.copy_from_slice(&accels);
                let mut sh = shield();
                let mut first = [Verdict::Advise(0.0); 8];
                sh.check(&map, &g, &proposed, &mut first);
                if sh.held_in_junction() + sh.deferred() > 0 {
                    return Ok(()); // no safe option for some vehicle: nothing to be idempotent about
                }
                let again: [f32; 8] = core::array::from_fn(|i| match first[i] {
                    Verdict::Advise(a) => a,
                    Verdict::LocalPlanning(_) => f32::NAN,
                });
                let mut second = [Verdict::Advise(0.0); 8];
                let mut sh = shield();
                sh.check(&map, &g, &again, &mut second);
                for (a, b) in first.iter().zip(second.iter()) {
                    match (a, b) {
                        (Verdict::Advise(x), Verdict::Advise(y)) => prop_assert_eq!(x, y),
                        (Verdict::LocalPlanning(_), Verdict::LocalPlanning(_)) => {}
                        _ => prop_assert!(false, "{:?} became {:?}", a, b),
                    }
                }
                prop_assert_eq!(sh.substituted(), 0);
                Ok(())
            })
            .unwrap();
    }

    /// The collision measured in SUMO: a left-turner inside the junction and a crossing left-turner
    /// approaching. The one inside keeps the policy's advice; the approaching one is told to brake before the
    /// zone, instead of being handed to a planner that would enter behind the RSU's back.
    #[test]
    fn a_vehicle_inside_the_junction_keeps_its_advice_and_the_approaching_one_brakes() {
        let map = IntersectionMap::paper();
        let (inside_path, approaching_path) = (0..map.path_count() as u8)
            .flat_map(|a| (0..map.path_count() as u8).map(move |b| (a, b)))
            .find(|&(a, b)| {
                let (pa, pb) = (map.path(a).unwrap(), map.path(b).unwrap());
                pa.turn == crate::map::Turn::Left
                    && pb.turn == crate::map::Turn::Left
                    && pa.approach != pb.approach
                    && map.conflict_point(a, b).is_some_and(|p| p.kind == ConflictKind::Crossing)
            })
            .unwrap();
        let (s_inside, s_approaching) = map.conflict(inside_path, approaching_path).unwrap();
        let entry = map.path(inside_path).unwrap().entry_m;
        assert!(s_inside - 2.0 > entry, "the point is inside the junction");
        let vs =
            [vehicle(1, inside_path, s_inside - 2.0, 1.0), vehicle(2, approaching_path, s_approaching - 25.0, 8.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = 2.0;
        proposed[1] = 2.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::Advise(2.0));
        assert!(matches!(verdicts[1], Verdict::Advise(a) if a < 0.0), "{:?}", verdicts[1]);
    }

    /// Recursive feasibility: vehicles that follow the shield's advice exactly, whatever the policy proposes,
    /// never collide, and a vehicle the shield advised is never handed to local planning later, nor left
    /// without a safe option, on random busy scenes of the paper map run for 8 s.
    #[test]
    fn followed_advice_stays_feasible() {
        use proptest::prelude::*;
        use proptest::test_runner::{Config, TestRunner};
        let map = IntersectionMap::paper();
        let paths = map.path_count() as u8;
        let vehicle_strategy = (0..paths, 0.0f32..0.5, 0.0f32..14.0);
        let scene =
            (proptest::collection::vec(vehicle_strategy, 2..=8), proptest::collection::vec(-8.0f32..8.0, 80 * 8));
        let mut runner = TestRunner::new(Config { cases: 300, ..Config::default() });
        let ran = core::cell::Cell::new(0);
        runner
            .run(&scene, |(specs, accels)| {
                let mut vs = scene_vehicles(&map, &specs);
                let mut sh = shield();
                for tick in 0..80 {
                    let mut g = G::new();
                    if g.build(&map, &vs, 0.5).is_err() {
                        prop_assert!(tick > 0, "vehicles on top of each other");
                        return Ok(()); // not a scene
                    }
                    let mut proposed = [0.0; 8];
                    proposed.copy_from_slice(&accels[tick * 8..tick * 8 + 8]);
                    let mut verdicts = [Verdict::Advise(0.0); 8];
                    sh.check(&map, &g, &proposed, &mut verdicts);
                    let advised = verdicts[..vs.len()].iter().all(|v| matches!(v, Verdict::Advise(_)));
                    if tick == 0 && (!advised || sh.held_in_junction() > 0) {
                        return Ok(()); // an unsafe start: nothing to continue
                    }
                    prop_assert!(advised, "tick {}: {:?}", tick, &verdicts[..vs.len()]);
                    prop_assert_eq!(sh.held_in_junction(), 0, "tick {}", tick);
                    if tick == 0 {
                        ran.set(ran.get() + 1);
                    }
                    // Everyone does exactly what it was told for one period; those at the end of their path leave.
                    let mut next: heapless::Vec<Vehicle, 8> = heapless::Vec::new();
                    for (v, verdict) in vs.iter().zip(verdicts.iter()) {
                        let Verdict::Advise(a) = *verdict else { unreachable!() };
                        let mut t = [0.0; HORIZON_STEPS + 1];
                        sh.roll(v, a, &mut t);
                        let speed = (v.speed_mps + a * 0.1).clamp(0.0, sh.config().max_speed_mps);
                        if t[1] < map.path(v.path).unwrap().length_m {
                            let _ = next.push(Vehicle { s_m: t[1], speed_mps: speed, ..*v });
                        }
                    }
                    vs = next;
                    // And nobody touches: no two bodies on one lane overlap, none meet at a crossing point.
                    for (i, a) in vs.iter().enumerate() {
                        for b in &vs[i + 1..] {
                            let (pa, pb) = (map.path(a.path).unwrap(), map.path(b.path).unwrap());
                            let lane_gap = if pa.approach == pb.approach
                                && a.s_m.max(b.s_m) - VEHICLE_LENGTH_M < pa.entry_m + DIVERGE_M
                            {
                                Some((a.s_m - b.s_m).abs())
                            } else if pa.exit == pb.exit && a.s_m > pa.exit_m && b.s_m > pb.exit_m {
                                Some(((a.s_m - pa.exit_m) - (b.s_m - pb.exit_m)).abs())
                            } else {
                                None
                            };
                            prop_assert!(
                                lane_gap.is_none_or(|g| g >= VEHICLE_LENGTH_M),
                                "tick {}: {:?} {:?}",
                                tick,
                                a,
                                b
                            );
                            if let Some((sa, sb)) = map.conflict(a.path, b.path)
                                && map.conflict_point(a.path, b.path).unwrap().kind == ConflictKind::Crossing
                            {
                                let on = |s: f32, p: f32| s > p - 1.0 && s - VEHICLE_LENGTH_M < p + 1.0;
                                prop_assert!(!(on(a.s_m, sa) && on(b.s_m, sb)), "tick {}: {:?} {:?}", tick, a, b);
                            }
                        }
                    }
                }
                Ok(())
            })
            .unwrap();
        assert!(ran.get() > 50, "only {} scenes started safely", ran.get());
    }

    /// The collision measured in SUMO with the shield on (seed 102, ω = 0): a north → east left-turner stands
    /// with its front 0.37 m out on the exit lane, its way out blocked by a vehicle standing further down
    /// that lane; its rear is past the centre-line point where it crossed the east → south left turn, so the
    /// graph no longer links the two, but its body is still in that zone. The east → south left-turner,
    /// standing just past its stop line, is told by the policy to go: it must wait, whatever the graph says.
    #[test]
    fn a_rear_past_the_crossing_point_still_blocks_the_zone() {
        let map = IntersectionMap::paper();
        let sh = shield();
        let (standing_path, starting_path, blocker_path) = (8, 5, 10);
        let point = *map.conflict_point(standing_path, starting_path).unwrap();
        assert_eq!(point.kind, ConflictKind::Crossing);
        let (s_standing, s_starting) = map.conflict(standing_path, starting_path).unwrap();
        let (standing_exit, blocker_exit) =
            (map.path(standing_path).unwrap().exit_m, map.path(blocker_path).unwrap().exit_m);
        assert_eq!(map.path(standing_path).unwrap().exit, map.path(blocker_path).unwrap().exit);
        let vs = [
            vehicle(1, standing_path, standing_exit + 0.37, 0.0),
            vehicle(2, starting_path, map.path(starting_path).unwrap().entry_m + 0.05, 0.0),
            vehicle(3, blocker_path, blocker_exit + 15.0, 0.0),
        ];
        // How far either side of the point a body 2 m wide overlaps the other lane (at 70°: 1.42 m).
        let theta = point.angle_rad;
        let extent = 0.5 * sh.config().vehicle_width_m * (1.0 / theta.sin() + 1.0 / theta.tan());
        let rear = vs[0].s_m - VEHICLE_LENGTH_M;
        assert!(rear > s_standing && rear < s_standing + extent, "rear {} point {s_standing}", rear);
        let mut g = G::new();
        g.build(&map, &vs, 0.0).unwrap();
        assert!(
            !g.edges().iter().any(|e| (e.source, e.target) == (0, 1) || (e.source, e.target) == (1, 0)),
            "the graph has no edge between the two: the standing one has cleared the point"
        );
        // The policy has the standing one brake and the other one go; everyone follows the advice for 4 s.
        let mut proposed = [0.0; 8];
        proposed[..3].copy_from_slice(&[-1.62, 4.9, 0.0]);
        let mut vs: heapless::Vec<Vehicle, 8> = vs.iter().copied().collect();
        let mut sh = shield();
        for tick in 0..40 {
            let mut g = G::new();
            g.build(&map, &vs, 0.0).unwrap();
            let mut verdicts = [Verdict::Advise(0.0); 8];
            sh.check(&map, &g, &proposed, &mut verdicts);
            for (v, verdict) in vs.iter_mut().zip(verdicts.iter()) {
                let Verdict::Advise(a) = *verdict else { panic!("tick {tick}: {verdict:?}") };
                let mut t = [0.0; HORIZON_STEPS + 1];
                sh.roll(v, a, &mut t);
                *v = Vehicle { s_m: t[1], speed_mps: (v.speed_mps + a * 0.1).clamp(0.0, 13.89), ..*v };
            }
            let in_the_way = vs[0].s_m - VEHICLE_LENGTH_M < s_standing + extent;
            assert!(!(in_the_way && vs[1].s_m > s_starting - extent), "tick {tick}: {:?} hits {:?}", vs[1], vs[0]);
        }
    }

    /// Keep clear: braking gently would bring a lone vehicle to rest 1.3 m into the first conflict zone of its
    /// path (the straight movement's crossing with a left turn), where it would block that movement for as
    /// long as it waits; the shield has it brake harder and wait before the zone instead.
    #[test]
    fn a_vehicle_is_not_brought_to_rest_in_a_conflict_zone_ahead() {
        let map = IntersectionMap::paper();
        let sh = shield();
        let path = map.path(1).unwrap();
        assert_eq!(path.turn, crate::map::Turn::Straight);
        let (first_zone, _) = sh.box_span(&map, 1);
        // At 6.5 m/s, −2.25 m/s² stops in 9.4 m (2.9 s, inside the horizon), −4.5 m/s² in 4.7 m.
        let at = first_zone + 1.3 - 6.5 * 6.5 / 4.5;
        let mut g = G::new();
        g.build(&map, &[vehicle(1, 1, at, 6.5)], 0.5).unwrap();
        let mut proposed = [0.0; 8];
        proposed[0] = -2.25;
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut sh = shield();
        sh.check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::Advise(-4.5));
        assert_eq!(sh.substituted(), 1);
        // Short of the zone, the gentle stop stands.
        let mut g = G::new();
        g.build(&map, &[vehicle(1, 1, at - 2.0, 6.5)], 0.5).unwrap();
        sh.check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::Advise(-2.25));
        // 4 m closer, even −4.5 would rest in the box (0.6 m in): with nobody to yield to, it drives through.
        let mut g = G::new();
        g.build(&map, &[vehicle(1, 1, at + 4.0, 6.5)], 0.5).unwrap();
        sh.check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::Advise(0.0));
    }

    /// Keep clear against a crawl: holding 0.6 m/s half a metre before the first zone never reaches the next
    /// zone within the horizon and never comes to rest, but leaves the vehicle standing in the first zone as
    /// soon as anything crosses ahead of it. It stops short instead; from rest a gentle start is not a crawl,
    /// and a vehicle already crawling inside with its way clear is told to get out.
    #[test]
    fn a_vehicle_does_not_crawl_into_the_box() {
        let map = IntersectionMap::paper();
        let sh = shield();
        let (first_zone, _) = sh.box_span(&map, 1);
        let advice = |at: f32, speed: f32, proposal: f32| {
            let mut g = G::new();
            g.build(&map, &[vehicle(1, 1, at, speed)], 0.5).unwrap();
            let mut proposed = [0.0; 8];
            proposed[0] = proposal;
            let mut verdicts = [Verdict::Advise(0.0); 8];
            shield().check(&map, &g, &proposed, &mut verdicts);
            verdicts[0]
        };
        assert_eq!(advice(first_zone - 0.5, 0.6, 0.0), Verdict::Advise(-2.25));
        assert_eq!(advice(first_zone - 0.5, 0.0, 0.5), Verdict::Advise(0.5));
        assert_eq!(advice(first_zone + 1.0, 0.3, 0.0), Verdict::Advise(5.0));
        // Holding a brisk speed through the box is getting through, not crawling.
        assert_eq!(advice(first_zone - 0.5, 8.0, 0.0), Verdict::Advise(0.0));
    }
}
