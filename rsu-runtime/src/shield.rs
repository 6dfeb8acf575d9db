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
//! The shield corrects rather than only vetoes. Vehicles are decided one at a time, the one furthest along
//! its path first (inside the junction before those still approaching it): each gets the policy's proposal
//! if that is safe, else the safe alternative closest to it (hold speed, brake at `fallback_decel / 2`, brake
//! at `fallback_decel`, full throttle). "Safe" is judged against the vehicles already decided (their chosen
//! trajectories) and against the undecided ones *braking* at `fallback_decel`, which keeps braking open to
//! every later vehicle. Handing a vehicle to local planning is the last resort, because a vehicle that
//! entered the junction under the RSU's advice is not protected by the right-of-way rules its own planner
//! follows (measured in SUMO: two vehicles handed back inside the junction collided).
//!
//! A vehicle that plans locally (invalid output, or no safe option) has unknown future motion, bounded by
//! braking at `fallback_decel` and accelerating at `fallback_accel` up to the speed limit; a last check of
//! every pair against those bounds sends both vehicles of a failing pair to local planning, repeated until no
//! further vehicle fails (at most `N` rounds). NaN or infinite proposals never pass. Nothing allocates; the
//! trajectories live in the shield (`3 × N × (steps + 1)` floats).

use crate::graph::{DIVERGE_M, Graph, RelationKind, VEHICLE_LENGTH_M, Vehicle};
use crate::map::{ConflictKind, ConflictPoint, IntersectionMap};
use crate::message::LocalPlanningReason;

/// Prediction steps of the horizon (3 s at 0.1 s).
pub const HORIZON_STEPS: usize = 30;
/// Crossing angles below this are treated as this, radians (15°).
pub const MIN_CROSSING_ANGLE_RAD: f32 = 0.2618;
/// Safe alternatives tried after a failing proposal.
const ALTERNATIVES: usize = 4;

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

/// The shield, with its prediction scratch for `N` vehicles.
pub struct Shield<const N: usize> {
    config: ShieldConfig,
    /// The advised trajectory of each decided vehicle (scratch for candidates before that).
    chosen: [Trajectory; N],
    /// Braking at `fallback_decel`: an undecided vehicle's guaranteed option, a local planner's slowest.
    brake: [Trajectory; N],
    /// Accelerating at `fallback_accel`: a local planner's fastest.
    surge: [Trajectory; N],
    /// Alternatives the last check advised instead of a failing proposal.
    substituted: usize,
}

/// How far the shield has got with one slot.
#[derive(Clone, Copy, PartialEq)]
enum Stage {
    /// Not decided yet: assumed to brake.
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
            chosen: [[0.0; HORIZON_STEPS + 1]; N],
            brake: [[0.0; HORIZON_STEPS + 1]; N],
            surge: [[0.0; HORIZON_STEPS + 1]; N],
            substituted: 0,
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
        let mut stage = [Stage::Local; N];
        let mut order = [0u8; N];
        let mut progress = [0.0f32; N];
        for (slot, node) in nodes.iter().enumerate() {
            let mut trajectory = [0.0; HORIZON_STEPS + 1];
            self.roll(&node.vehicle, -self.config.fallback_decel_mps2, &mut trajectory);
            self.brake[slot] = trajectory;
            self.roll(&node.vehicle, self.config.fallback_accel_mps2, &mut trajectory);
            self.surge[slot] = trajectory;
            if matches!(verdicts[slot], Verdict::Advise(_)) {
                stage[slot] = Stage::Undecided;
            }
            let entry = map.path(node.vehicle.path).map_or(0.0, |p| p.entry_m);
            progress[slot] = node.vehicle.s_m - entry;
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
            let alternatives =
                [0.0, -0.5 * self.config.fallback_decel_mps2, -self.config.fallback_decel_mps2, self.config.a_max_mps2];
            for (c, &a) in candidates[1..].iter_mut().zip(alternatives.iter()) {
                *c = self.clamp(a, vehicle.speed_mps);
            }
            // The alternatives closest to what the policy wanted first; of two as close, the lower acceleration.
            candidates[1..]
                .sort_unstable_by(|a, b| (a - proposal).abs().total_cmp(&(b - proposal).abs()).then(a.total_cmp(b)));
            let mut verdict = Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected);
            for (k, &accel) in candidates.iter().enumerate() {
                let mut trajectory = [0.0; HORIZON_STEPS + 1];
                self.roll(vehicle, accel, &mut trajectory);
                if self.compatible(map, graph, slot, &trajectory, &stage) {
                    self.chosen[slot] = trajectory;
                    verdict = Verdict::Advise(accel);
                    self.substituted += usize::from(k > 0);
                    break;
                }
            }
            stage[slot] = if matches!(verdict, Verdict::Advise(_)) { Stage::Advised } else { Stage::Local };
            verdicts[slot] = verdict;
        }
        self.settle(map, graph, &mut stage, verdicts);
    }

    /// The final check of every pair with what is now decided: both vehicles of a failing pair plan locally.
    /// Each round can only move vehicles from advised to local, so N + 1 rounds reach the fixed point.
    fn settle<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        stage: &mut [Stage; N],
        verdicts: &mut [Verdict; N],
    ) {
        for _ in 0..=graph.nodes().len() {
            let mut changed = false;
            for e in graph.edges() {
                let (src, dst) = (e.source as usize, e.target as usize);
                // Crossing edges come in both directions; check each pair once.
                if e.relation.kind() == RelationKind::Crossing && src > dst {
                    continue;
                }
                if stage[src] != Stage::Advised && stage[dst] != Stage::Advised {
                    continue;
                }
                let safe = match e.relation.kind() {
                    RelationKind::Crossing => self.crossing_safe(
                        map,
                        graph,
                        (src, self.motion(src, stage[src])),
                        (dst, self.motion(dst, stage[dst])),
                    ),
                    RelationKind::SameLane => {
                        stage[dst] != Stage::Advised
                            || self.headway_safe(
                                map,
                                graph,
                                (src, self.motion(src, stage[src])),
                                dst,
                                &self.chosen[dst],
                            )
                    }
                };
                if !safe {
                    for s in [src, dst] {
                        if stage[s] == Stage::Advised {
                            stage[s] = Stage::Local;
                            verdicts[s] = Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected);
                            changed = true;
                        }
                    }
                }
            }
            if !changed {
                break;
            }
        }
    }

    /// What the shield assumes of a slot at `stage`.
    fn motion(&self, slot: usize, stage: Stage) -> Motion<'_> {
        match stage {
            Stage::Advised => (&self.chosen[slot], &self.chosen[slot]),
            Stage::Undecided => (&self.brake[slot], &self.brake[slot]),
            Stage::Local => (&self.brake[slot], &self.surge[slot]),
        }
    }

    /// Whether `slot` following `trajectory` is safe with every neighbour as it stands.
    fn compatible<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        slot: usize,
        trajectory: &Trajectory,
        stage: &[Stage; N],
    ) -> bool {
        let own: Motion<'_> = (trajectory, trajectory);
        graph.edges().iter().all(|e| {
            let (src, dst) = (e.source as usize, e.target as usize);
            match e.relation.kind() {
                // Both directions are in the graph: the one into this slot suffices.
                RelationKind::Crossing if dst == slot => {
                    self.crossing_safe(map, graph, (slot, own), (src, self.motion(src, stage[src])))
                }
                RelationKind::SameLane if dst == slot => {
                    self.headway_safe(map, graph, (src, self.motion(src, stage[src])), slot, trajectory)
                }
                // A follower that plans locally keeps its own gap (the vehicle's planner follows its leader).
                RelationKind::SameLane if src == slot && stage[dst] != Stage::Local => {
                    let (follower, _) = self.motion(dst, stage[dst]);
                    self.headway_safe(map, graph, (slot, own), dst, follower)
                }
                _ => true,
            }
        })
    }

    /// Half-extent of the zone around a conflict point along either path, m.
    pub fn zone_radius_m(&self, point: &ConflictPoint) -> f32 {
        let base = self.config.conflict_radius_m;
        if point.kind == ConflictKind::Merge {
            // The bodies touch from `overlap` before the exit lane; after it the headway check also holds.
            return base.max(point.overlap_m);
        }
        // Below 15° the formula runs away; such a "crossing" is a merge in all but name.
        let theta = point.angle_rad.clamp(MIN_CROSSING_ANGLE_RAD, core::f32::consts::FRAC_PI_2);
        let overlap = 0.5 * self.config.vehicle_width_m * (1.0 / libm::sinf(theta) + 1.0 / libm::tanf(theta));
        base + (overlap - 0.5 * self.config.vehicle_width_m).max(0.0)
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

    fn crossing_safe<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        (a, motion_a): (usize, Motion<'_>),
        (b, motion_b): (usize, Motion<'_>),
    ) -> bool {
        let (va, vb) = (&graph.nodes()[a].vehicle, &graph.nodes()[b].vehicle);
        let Some(point) = map.conflict_point(va.path, vb.path) else { return true };
        let (sa, sb) = if point.path_a == va.path { (point.s_a_m, point.s_b_m) } else { (point.s_b_m, point.s_a_m) };
        let radius = self.zone_radius_m(point);
        let (Some(ia), Some(ib)) = (self.occupancy(motion_a, sa, radius), self.occupancy(motion_b, sb, radius)) else {
            return true;
        };
        let margin = libm::ceilf(self.config.time_margin_s / self.config.dt_s) as usize;
        // Disjoint with the margin on either side.
        ia.1 + margin < ib.0 || ib.1 + margin < ia.0
    }

    /// Whether `follower` on `follower_t` keeps `min_gap` behind `leader` (slowest case of its motion).
    fn headway_safe<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        (leader, (leader_t, _)): (usize, Motion<'_>),
        follower: usize,
        follower_t: &Trajectory,
    ) -> bool {
        let (vl, vf) = (&graph.nodes()[leader].vehicle, &graph.nodes()[follower].vehicle);
        let (Some(pl), Some(pf)) = (map.path(vl.path), map.path(vf.path)) else { return true };
        // Lane coordinates: path positions for the same path or approach, exit-lane positions after a merge.
        let (offset_l, offset_f, approach_only) = if vl.path == vf.path {
            (0.0, 0.0, false)
        } else if pl.approach == pf.approach {
            (0.0, 0.0, true)
        } else {
            (pl.exit_m, pf.exit_m, false)
        };
        for (&sl, &sf) in leader_t.iter().zip(follower_t.iter()) {
            if approach_only && sl - VEHICLE_LENGTH_M >= pl.entry_m + DIVERGE_M {
                break; // the leader has turned off the shared approach lane
            }
            let gap = (sl - offset_l - VEHICLE_LENGTH_M) - (sf - offset_f);
            if gap < self.config.min_gap_m {
                return false;
            }
        }
        true
    }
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
        assert_eq!(shallow[0], Verdict::Advise(0.0));
        assert_eq!(shallow[1], Verdict::Advise(-4.5));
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
    /// random busy scenes of the paper map with random proposals (local planners stay local).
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
                let vs: heapless::Vec<Vehicle, 8> = specs
                    .iter()
                    .enumerate()
                    .map(|(i, &(path, at, speed))| {
                        let length = map.path(path).unwrap().length_m;
                        vehicle(i as u32 + 1, path, at * length, speed)
                    })
                    .collect();
                let mut g = G::new();
                if g.build(&map, &vs, 0.5).is_err() {
                    return Ok(()); // vehicles on top of each other: not a scene
                }
                let mut proposed = [0.0; 8];
                proposed.copy_from_slice(&accels);
                let mut sh = shield();
                let mut first = [Verdict::Advise(0.0); 8];
                sh.check(&map, &g, &proposed, &mut first);
                let again: [f32; 8] = core::array::from_fn(|i| match first[i] {
                    Verdict::Advise(a) => a,
                    Verdict::LocalPlanning(_) => f32::NAN,
                });
                let mut second = [Verdict::Advise(0.0); 8];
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
}
