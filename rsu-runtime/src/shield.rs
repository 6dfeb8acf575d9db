//! The safety shield: the paper's sanity check before a manoeuvre is advertised (Sec. 4, after Klimke et al.).
//!
//! Every controlled vehicle is rolled forward over a short horizon under its proposed (clamped)
//! acceleration. A pair fails when
//! - **conflict zone:** two vehicles with a shared conflict point ahead would occupy it at overlapping times
//!   (a vehicle occupies a point from `radius` before its front reaches it until its rear is `radius`
//!   past it; the intervals must stay `time_margin` apart). At a crossing of angle θ, a body of width `W`
//!   overlaps the other lane for `W/2·(1/sin θ + 1/tan θ)` either side of the point along its path, which is
//!   `W/2` at a right angle and grows fast for shallow crossings, so the radius grows by the difference; or
//! - **headway:** a follower would come closer than `min_gap` to its leader's rear on a shared lane.
//!
//! Both vehicles of a failing pair are told to plan locally. Their future motion is then unknown, so the
//! check is repeated with each fallen-back vehicle bounded by two extremes, keeping its speed and braking
//! at `fallback_decel`, until no further vehicle fails (at most `N` rounds). NaN or infinite proposals
//! never pass. Nothing allocates; the trajectories live in the shield (`N × (steps + 1)` floats).

use crate::graph::{DIVERGE_M, Graph, RelationKind, VEHICLE_LENGTH_M, Vehicle};
use crate::map::{ConflictKind, IntersectionMap};
use crate::message::LocalPlanningReason;

/// Prediction steps of the horizon (3 s at 0.1 s).
pub const HORIZON_STEPS: usize = 30;
/// Crossing angles below this are treated as this, radians (15°).
pub const MIN_CROSSING_ANGLE_RAD: f32 = 0.2618;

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
    /// Deceleration assumed for a vehicle that plans locally, m/s² (positive).
    pub fallback_decel_mps2: f32,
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

/// The shield, with its prediction scratch for `N` vehicles.
pub struct Shield<const N: usize> {
    config: ShieldConfig,
    proposed: [Trajectory; N],
    cruise: [Trajectory; N],
    brake: [Trajectory; N],
}

impl<const N: usize> Shield<N> {
    /// A shield with `config`.
    pub fn new(config: ShieldConfig) -> Self {
        Self {
            config,
            proposed: [[0.0; HORIZON_STEPS + 1]; N],
            cruise: [[0.0; HORIZON_STEPS + 1]; N],
            brake: [[0.0; HORIZON_STEPS + 1]; N],
        }
    }

    /// Its configuration.
    pub fn config(&self) -> &ShieldConfig {
        &self.config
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

    /// Only clamps `proposed` into the bounds (non-finite values become local planning), for the slots of
    /// `graph`; the rest are over capacity. What the RSU advertises with the shield switched off.
    ///
    /// Besides `[a_min, a_max]`, an acceleration may not take a vehicle above the speed limit within one
    /// period (a vehicle already above it is told to slow down, as hard as `a_min` allows).
    pub fn clamp_only<const E: usize>(&self, graph: &Graph<N, E>, proposed: &[f32; N], verdicts: &mut [Verdict; N]) {
        let (lo, hi) = (self.config.a_min_mps2, self.config.a_max_mps2);
        let nodes = graph.nodes();
        for (slot, (verdict, &a)) in verdicts.iter_mut().zip(proposed.iter()).enumerate() {
            *verdict = if slot >= nodes.len() {
                Verdict::LocalPlanning(LocalPlanningReason::OverCapacity)
            } else if a.is_finite() {
                let to_limit = (self.config.max_speed_mps - nodes[slot].vehicle.speed_mps) / self.config.period_s;
                Verdict::Advise(a.min(to_limit).clamp(lo, hi))
            } else {
                Verdict::LocalPlanning(LocalPlanningReason::InvalidPolicyOutput)
            };
        }
    }

    /// Checks `proposed` accelerations for the vehicles of `graph`, writing one verdict per node slot.
    pub fn check<const E: usize>(
        &mut self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        proposed: &[f32; N],
        verdicts: &mut [Verdict; N],
    ) {
        let nodes = graph.nodes();
        self.clamp_only(graph, proposed, verdicts);
        for (slot, node) in nodes.iter().enumerate() {
            let accel = if let Verdict::Advise(a) = verdicts[slot] { a } else { 0.0 };
            let mut trajectory = [0.0; HORIZON_STEPS + 1];
            self.roll(&node.vehicle, accel, &mut trajectory);
            self.proposed[slot] = trajectory;
            self.roll(&node.vehicle, 0.0, &mut trajectory);
            self.cruise[slot] = trajectory;
            self.roll(&node.vehicle, -self.config.fallback_decel_mps2, &mut trajectory);
            self.brake[slot] = trajectory;
        }
        // Each round can only move vehicles from Advise to LocalPlanning, so N + 1 rounds reach the fixed point.
        for _ in 0..=nodes.len() {
            let mut changed = false;
            for e in graph.edges() {
                let (src, dst) = (e.source as usize, e.target as usize);
                // Crossing edges come in both directions; check each pair once.
                if e.relation.kind() == RelationKind::Crossing && src > dst {
                    continue;
                }
                let advised = |s: usize, verdicts: &[Verdict; N]| matches!(verdicts[s], Verdict::Advise(_));
                if !advised(src, verdicts) && !advised(dst, verdicts) {
                    continue;
                }
                let safe = match e.relation.kind() {
                    RelationKind::Crossing => self.crossing_safe(map, graph, src, dst, verdicts),
                    RelationKind::SameLane => self.headway_safe(map, graph, src, dst, verdicts),
                };
                if !safe {
                    for s in [src, dst] {
                        if advised(s, verdicts) {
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

    /// Half-extent of the zone around a conflict point along either path, m.
    pub fn zone_radius_m(&self, kind: ConflictKind, angle_rad: f32) -> f32 {
        let base = self.config.conflict_radius_m;
        if kind == ConflictKind::Merge {
            return base; // the same-lane headway check takes over once the two share the exit lane
        }
        // Below 15° the formula runs away; such a "crossing" is a merge in all but name.
        let theta = angle_rad.clamp(MIN_CROSSING_ANGLE_RAD, core::f32::consts::FRAC_PI_2);
        let overlap = 0.5 * self.config.vehicle_width_m * (1.0 / libm::sinf(theta) + 1.0 / libm::tanf(theta));
        base + (overlap - 0.5 * self.config.vehicle_width_m).max(0.0)
    }

    /// Occupancy of a conflict point at `point_m` by one trajectory: `(first, last)` step, if any.
    fn occupancy(&self, t: &Trajectory, point_m: f32, radius_m: f32) -> Option<(usize, usize)> {
        let (from, to) = (point_m - radius_m, point_m + VEHICLE_LENGTH_M + radius_m);
        let inside = |s: f32| s >= from && s <= to;
        let first = t.iter().position(|&s| inside(s))?;
        let last = t.iter().rposition(|&s| inside(s)).unwrap_or(first);
        Some((first, last))
    }

    /// Occupancy interval of a slot: its proposed trajectory if advised, else the hull of cruising and braking.
    fn interval(&self, slot: usize, point_m: f32, radius_m: f32, advised: bool) -> Option<(usize, usize)> {
        if advised {
            return self.occupancy(&self.proposed[slot], point_m, radius_m);
        }
        match (
            self.occupancy(&self.cruise[slot], point_m, radius_m),
            self.occupancy(&self.brake[slot], point_m, radius_m),
        ) {
            (Some(a), Some(b)) => Some((a.0.min(b.0), a.1.max(b.1))),
            (Some(a), None) | (None, Some(a)) => Some(a),
            (None, None) => None,
        }
    }

    fn crossing_safe<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        a: usize,
        b: usize,
        verdicts: &[Verdict; N],
    ) -> bool {
        let (va, vb) = (&graph.nodes()[a].vehicle, &graph.nodes()[b].vehicle);
        let Some(point) = map.conflict_point(va.path, vb.path) else { return true };
        let (sa, sb) = if point.path_a == va.path { (point.s_a_m, point.s_b_m) } else { (point.s_b_m, point.s_a_m) };
        let radius = self.zone_radius_m(point.kind, point.angle_rad);
        let advised = |s: usize| matches!(verdicts[s], Verdict::Advise(_));
        let (Some(ia), Some(ib)) = (self.interval(a, sa, radius, advised(a)), self.interval(b, sb, radius, advised(b)))
        else {
            return true;
        };
        let margin = libm::ceilf(self.config.time_margin_s / self.config.dt_s) as usize;
        // Disjoint with the margin on either side.
        ia.1 + margin < ib.0 || ib.1 + margin < ia.0
    }

    fn headway_safe<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        leader: usize,
        follower: usize,
        verdicts: &[Verdict; N],
    ) -> bool {
        // A follower that plans locally keeps its own gap (the vehicle's planner follows its leader).
        if !matches!(verdicts[follower], Verdict::Advise(_)) {
            return true;
        }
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
        let leader_paths: [&Trajectory; 2] = if matches!(verdicts[leader], Verdict::Advise(_)) {
            [&self.proposed[leader], &self.proposed[leader]]
        } else {
            [&self.brake[leader], &self.cruise[leader]]
        };
        let follower_t = &self.proposed[follower];
        for leader_t in leader_paths {
            for (&sl, &sf) in leader_t.iter().zip(follower_t.iter()) {
                if approach_only && sl - VEHICLE_LENGTH_M >= pl.entry_m + DIVERGE_M {
                    break; // the leader has turned off the shared approach lane
                }
                let gap = (sl - offset_l - VEHICLE_LENGTH_M) - (sf - offset_f);
                if gap < self.config.min_gap_m {
                    return false;
                }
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
        assert!((sh.zone_radius_m(ConflictKind::Crossing, FRAC_PI_2) - base).abs() < 1e-5);
        assert_eq!(sh.zone_radius_m(ConflictKind::Merge, 0.0), base);
        let at = |deg: f32| sh.zone_radius_m(ConflictKind::Crossing, deg.to_radians());
        // W = 2 m: 1/sin 47.8° + 1/tan 47.8° − 1 = 1.258 m more than at a right angle.
        assert!((at(47.8) - (base + 1.258)).abs() < 0.01, "{}", at(47.8));
        assert!(at(30.0) > at(47.8) && at(47.8) > at(73.1) && at(73.1) > base);
        // Below 15° the extent stops growing instead of diverging.
        assert_eq!(at(5.0), at(15.0));
        assert!(at(0.0).is_finite());
    }

    /// A vehicle standing 3.2 m before a crossing point blocks the point at a shallow crossing (47.8°, the
    /// paper map's straight × left), where its body already overlaps the other lane, but not at a right angle.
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
        assert_eq!(shallow[1], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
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
    fn tailgating_is_rejected_for_the_follower_only() {
        let map = IntersectionMap::paper();
        // Leader brakes hard 8 m ahead, follower accelerates.
        let vs = [vehicle(1, 1, 80.0, 10.0), vehicle(2, 1, 72.0, 10.0)];
        let mut g = G::new();
        g.build(&map, &vs, 0.5).unwrap();
        let mut verdicts = [Verdict::Advise(0.0); 8];
        let mut proposed = [0.0; 8];
        proposed[0] = -5.0;
        proposed[1] = 3.0;
        shield().check(&map, &g, &proposed, &mut verdicts);
        assert_eq!(verdicts[0], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
        assert_eq!(verdicts[1], Verdict::LocalPlanning(LocalPlanningReason::ShieldRejected));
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
}
