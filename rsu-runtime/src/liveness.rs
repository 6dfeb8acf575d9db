//! Liveness whatever the policy says: a watcher that notices when the junction stops serving a vehicle, and
//! a first-come-first-served rule that takes over for the vehicles concerned until they have left.
//!
//! The shield ([`crate::shield`]) keeps the junction collision-free under any policy, but nothing in it makes
//! vehicles move: a policy that always brakes parks everybody before the stop line, and one that always
//! proposes 0 m/s² leaves every vehicle the shield once slowed down at rest. [`Liveness`] sits between the
//! policy and the shield ([`crate::rsu::Rsu::act`]): it rewrites the proposals of the vehicles it has taken
//! over, and the shield still filters every proposal, the fallback's included.
//!
//! # When it takes a vehicle over
//!
//! Per vehicle of the graph it keeps when it was first seen and a progress anchor (a time and a position; the
//! anchor moves on each time the vehicle has advanced [`LivenessConfig::progress_m`] beyond it). A vehicle is
//! *waiting* for the time since its anchor, so a vehicle at rest or creeping counts as waiting and one that
//! advances steadily does not. Vehicles past the box are watched as well: one standing on its exit lane
//! blocks the box behind it (measured in SUMO with a policy that always brakes). It is taken over
//! (enters the *fallback*) when
//! - it has stood idle with nothing in its way for [`LivenessConfig::idle_bound_ms`]: slower than
//!   [`IDLE_MPS`], no same-lane leader within [`LivenessConfig::free_gap_m`] ahead, and no vehicle of another
//!   approach it conflicts with past its stop line, or near their conflict point and moving (the policy holds
//!   it for no reason the scene shows; a policy that always brakes parks every vehicle so);
//! - it has waited [`LivenessConfig::wait_bound_ms`] outside the box, or [`LivenessConfig::box_wait_bound_ms`]
//!   inside it (a vehicle at rest in the box blocks other movements);
//! - it has been in the graph for [`LivenessConfig::approach_bound_ms`] (throughput far below demand: it
//!   moves, but far too slowly);
//! - junction-wide, vehicles have been waiting and no vehicle has got through the box (rear past its path's
//!   exit) for
//!   [`LivenessConfig::stall_bound_ms`]: then every vehicle waiting at least [`STILL_MS`] is taken over at once.
//!
//! A vehicle stays in the fallback until it leaves the graph (its trip is over, it went silent, or it is no
//! longer among the `N` nearest): once the policy has starved a vehicle it does not get it back halfway (a
//! policy that always brakes would stop it again on the exit lane and block the box behind it). The junction
//! returns to the policy by itself: vehicles that arrive later are the policy's until they wait too long.
//!
//! # The fallback rule
//!
//! First come, first served at the stop line, after the FCFS reservation baseline's idea but much simpler
//! (no time windows: the shield checks the timing). A fallback vehicle *requests* when its front first comes
//! within [`LivenessConfig::request_m`] of the stop line; requests are ranked by their time, then by vehicle
//! id. Each tick:
//! 1. **Occupying.** Every vehicle past its stop line and not through the box, and every vehicle that could no
//!    longer stop before the line braking at [`LivenessConfig::stop_decel_mps2`], occupies its path.
//! 2. **Grants, in rank order.** A requesting fallback vehicle before the line that is first on its approach
//!    (no vehicle between it and the line waits ungranted) is granted if no occupying, granted or earlier
//!    reserving vehicle of another approach has a conflict point with it that it has not yet cleared, and it
//!    is within the commit distance of the line (`v² / 2b + 0.3 v + 4 m`, `b` =
//!    [`LivenessConfig::comfort_decel_mps2`]); otherwise it *reserves* its path, so that later requests cannot
//!    overtake it.
//! 3. **Proposals.** A fallback vehicle that is granted or occupying drives: free-road acceleration towards the
//!    speed limit, at most an IDM term behind each same-lane leader the graph names. Any other fallback
//!    vehicle approaches and stops 1 m before its stop line. A vehicle the policy still drives, before its
//!    stop line and able to stop there, whose path conflicts with a granted or reserving fallback vehicle is
//!    *concerned*: it is told to stop at the line as well (else a stream of policy-driven vehicles could starve
//!    the fallback). Every other vehicle keeps its policy's proposal.
//!
//! Why nobody waits forever (the property test `tests/liveness.rs` checks it in kinematic stepping with
//! adversarial policies): a waiting vehicle enters the fallback within a bounded time; the earliest-ranked
//! request of each approach head can only be held by vehicles that occupy or were granted before it, and no
//! later request, fallback or policy-driven, may enter a conflict with it; occupying and granted vehicles are
//! told to drive, and a vehicle the shield holds in the box is itself taken over after
//! [`LivenessConfig::box_wait_bound_ms`]. What it cannot undo is a deadlock the shield itself chose (two
//! vehicles standing in each other's zones inside the box); the shield's keep-clear rule exists to avoid it.
//!
//! Fixed capacity: one entry per graph slot (`N`), no allocation, nothing that can panic on any input
//! (unknown paths are treated as not controlled; non-finite positions never compare as progress).

use heapless::Vec;

use crate::graph::{Graph, RelationKind, VEHICLE_LENGTH_M, Vehicle, shared_lane};
use crate::map::IntersectionMap;
use crate::shield::ShieldConfig;

/// A vehicle counts as waiting for the junction-wide trigger once it has waited this long, ms (a vehicle
/// that just braked for a crossing one is not yet "waiting").
pub const STILL_MS: u64 = 2000;

/// Below this speed a vehicle is idle, m/s.
pub const IDLE_MPS: f32 = 0.5;
/// A vehicle of another approach at more than this before its conflict point does not obstruct, m.
const OBSTRUCTION_RANGE_M: f32 = 40.0;
/// A vehicle of another approach moving slower than this does not obstruct (unless past its line), m/s.
const OBSTRUCTION_MPS: f32 = 1.0;

/// Margin kept before the stop line by a vehicle told to stop there, m.
const STOP_MARGIN_M: f32 = 1.0;
/// Standstill part of the commit distance, m.
const COMMIT_MIN_M: f32 = 4.0;
/// Reaction part of the commit distance, s.
const COMMIT_REACTION_S: f32 = 0.3;
/// IDM desired time headway, s.
const IDM_T_S: f32 = 1.2;
/// IDM standstill gap, m.
const IDM_S0_M: f32 = 2.5;

/// The watcher's bounds and the fallback rule's parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LivenessConfig {
    /// Watch and fall back at all. Off only to measure what a policy does alone.
    pub enabled: bool,
    /// A vehicle idle with nothing in its way this long enters the fallback, ms.
    pub idle_bound_ms: u64,
    /// A same-lane leader closer than this ahead is in the way, m (bumper to bumper).
    pub free_gap_m: f32,
    /// A vehicle outside the box (before or past it) that has waited this long enters the fallback, ms.
    pub wait_bound_ms: u64,
    /// A vehicle inside the box that has waited this long enters the fallback, ms.
    pub box_wait_bound_ms: u64,
    /// Junction-wide: vehicles waiting and none through the box for this long puts every waiting vehicle
    /// into the fallback, ms.
    pub stall_bound_ms: u64,
    /// A vehicle in the graph this long enters the fallback, ms.
    pub approach_bound_ms: u64,
    /// A vehicle that advanced less than this since its anchor is waiting, m.
    pub progress_m: f32,
    /// A fallback vehicle requests the junction when its front is this close to the stop line, m.
    pub request_m: f32,
    /// Acceleration of a fallback vehicle on a free road, m/s² (clamped into the policy's bounds).
    pub accel_mps2: f32,
    /// Comfortable braking, for the commit distance and stopping at the line, m/s².
    pub comfort_decel_mps2: f32,
    /// Braking a vehicle can be told; one that cannot stop before the line with it occupies its path, m/s².
    pub stop_decel_mps2: f32,
}

impl Default for LivenessConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            idle_bound_ms: 2_000,
            free_gap_m: 15.0,
            wait_bound_ms: 15_000,
            box_wait_bound_ms: 5_000,
            stall_bound_ms: 10_000,
            approach_bound_ms: 120_000,
            progress_m: 5.0,
            request_m: 30.0,
            accel_mps2: 2.6,
            comfort_decel_mps2: 2.5,
            stop_decel_mps2: 4.5,
        }
    }
}

/// What the watcher knows of one graph vehicle.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Entry {
    id: u32,
    path: u8,
    first_seen_ms: u64,
    anchor_ms: u64,
    anchor_s_m: f32,
    /// When its front first came within `request_m` of the stop line (while in the fallback or not).
    requested_ms: Option<u64>,
    /// Since when it has stood idle with nothing in its way.
    idle_since_ms: Option<u64>,
    /// Rear past the path's exit.
    through: bool,
    /// Taken over by the fallback rule.
    fallback: bool,
}

/// Counters of the watcher since it started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LivenessStats {
    /// Vehicles taken over by the fallback rule (each counted once per entry).
    pub entries: u64,
    /// Of `entries`: taken over for standing idle with nothing in the way.
    pub entries_idle: u64,
    /// Of `entries`: taken over for waiting (before or inside the box).
    pub entries_waiting: u64,
    /// Of `entries`: taken over for being in the graph too long.
    pub entries_slow: u64,
    /// Of `entries`: taken over by a junction-wide stall.
    pub entries_stall: u64,
    /// Junction-wide stalls detected.
    pub junction_stalls: u64,
    /// Proposals the fallback rule wrote (vehicle-steps): fallback vehicles and concerned ones.
    pub vehicle_steps: u64,
    /// Of `vehicle_steps`: policy-driven vehicles told to stop at the line for a fallback vehicle.
    pub concerned_steps: u64,
}

/// How one slot is decided in [`Liveness::apply`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    /// The policy's proposal stands.
    Policy,
    /// Drive through (granted or occupying fallback vehicle).
    Go,
    /// Approach and stop before the line (fallback vehicle not granted, or concerned).
    Stop,
}

/// The watcher and the fallback rule for at most `N` graph vehicles (see the module docs).
pub struct Liveness<const N: usize> {
    config: LivenessConfig,
    /// The shield's zone geometry (and action bounds), for when a vehicle has cleared a conflict point.
    zone: ShieldConfig,
    entries: Vec<Entry, N>,
    /// Since when vehicles have waited with none getting through the box, ms.
    stall_since_ms: Option<u64>,
    stats: LivenessStats,
    /// Vehicles in the fallback after the last [`Liveness::apply`].
    active: usize,
}

impl<const N: usize> Liveness<N> {
    /// A watcher with `config` that has seen nothing yet; `zone` is the shield's configuration (its zone
    /// radius decides when a vehicle has cleared a conflict point; its action bounds clamp the fallback's
    /// proposals).
    pub fn new(config: LivenessConfig, zone: ShieldConfig) -> Self {
        Self { config, zone, entries: Vec::new(), stall_since_ms: None, stats: LivenessStats::default(), active: 0 }
    }

    /// Its configuration.
    pub fn config(&self) -> &LivenessConfig {
        &self.config
    }

    /// Counters.
    pub fn stats(&self) -> LivenessStats {
        self.stats
    }

    /// Vehicles in the fallback as of the last [`Liveness::apply`].
    pub fn active(&self) -> usize {
        self.active
    }

    /// Whether vehicle `id` is in the fallback.
    pub fn in_fallback(&self, id: u32) -> bool {
        self.entries.iter().any(|e| e.id == id && e.fallback)
    }

    /// Updates the watcher with `graph` at `now_ms` and rewrites `proposed` for the vehicles the fallback
    /// rule decides (see the module docs), clamped into the shield configuration's action bounds. Returns
    /// how many proposals it wrote.
    pub fn apply<const E: usize>(
        &mut self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        now_ms: u64,
        proposed: &mut [f32; N],
    ) -> usize {
        let bounds = (self.zone.a_min_mps2, self.zone.a_max_mps2);
        if !self.config.enabled {
            self.entries.clear();
            self.active = 0;
            return 0;
        }
        self.watch(map, graph, now_ms);
        let nodes = graph.nodes();
        let mut entry_of = [None::<usize>; N];
        for (slot, node) in nodes.iter().enumerate().take(N) {
            entry_of[slot] = self.entries.iter().position(|e| e.id == node.vehicle.id);
        }
        let fallback = |slot: usize| entry_of[slot].and_then(|k| self.entries.get(k)).is_some_and(|e| e.fallback);
        self.active = (0..nodes.len().min(N)).filter(|&s| fallback(s)).count();
        if self.active == 0 {
            return 0;
        }
        let roles = self.roles(map, graph, &entry_of);
        let mut written = 0;
        for (slot, node) in nodes.iter().enumerate().take(N) {
            let accel = match roles[slot] {
                Role::Policy => continue,
                Role::Go => self.drive(map, graph, slot),
                Role::Stop => self.stop_at_line(map, graph, slot, &node.vehicle),
            };
            // Non-finite only for a vehicle on an unknown path (never in a built graph): leave it to the shield.
            // min then max: no panic on odd bounds (NaN or reversed), unlike `clamp`.
            proposed[slot] = if accel.is_finite() { accel.min(bounds.1).max(bounds.0) } else { accel };
            written += 1;
            if !fallback(slot) {
                self.stats.concerned_steps += 1;
            }
        }
        self.stats.vehicle_steps += written as u64;
        written
    }

    /// Updates the entries from `graph`: forgets vehicles no longer in it, adds new ones, moves anchors,
    /// notes requests and crossings, and takes vehicles over.
    fn watch<const E: usize>(&mut self, map: &IntersectionMap, graph: &Graph<N, E>, now_ms: u64) {
        let nodes = graph.nodes();
        let in_graph = |e: &Entry| nodes.iter().any(|n| n.vehicle.id == e.id && n.vehicle.path == e.path);
        self.entries.retain(|e| in_graph(e));
        let config = self.config;
        let mut crossed = false;
        let mut waiting = false;
        for (slot, node) in nodes.iter().enumerate() {
            let v = &node.vehicle;
            let idle = v.speed_mps < IDLE_MPS && !self.obstructed(map, graph, slot);
            let Some(path) = map.path(v.path) else { continue };
            let k = match self.entries.iter().position(|e| e.id == v.id) {
                Some(k) => k,
                None => {
                    let entry = Entry {
                        id: v.id,
                        path: v.path,
                        first_seen_ms: now_ms,
                        anchor_ms: now_ms,
                        anchor_s_m: v.s_m,
                        requested_ms: None,
                        idle_since_ms: None,
                        through: v.s_m - VEHICLE_LENGTH_M >= path.exit_m,
                        fallback: false,
                    };
                    // The graph holds at most N vehicles and the entries only graph vehicles: always room.
                    if self.entries.push(entry).is_err() {
                        continue;
                    }
                    self.entries.len() - 1
                }
            };
            let Some(e) = self.entries.get_mut(k) else { continue };
            // Forward progress moves the anchor; a report behind the anchor (noise) restarts it there.
            if !(v.s_m - e.anchor_s_m < config.progress_m && v.s_m >= e.anchor_s_m - config.progress_m) {
                e.anchor_ms = now_ms;
                e.anchor_s_m = v.s_m;
            }
            if e.requested_ms.is_none() && path.entry_m - v.s_m <= config.request_m {
                e.requested_ms = Some(now_ms);
            }
            if !e.through && v.s_m - VEHICLE_LENGTH_M >= path.exit_m {
                e.through = true;
                crossed = true;
            }
            e.idle_since_ms = if idle { Some(e.idle_since_ms.unwrap_or(now_ms)) } else { None };
            if e.fallback {
                continue;
            }
            let waited = now_ms.saturating_sub(e.anchor_ms);
            let idled = e.idle_since_ms.is_some_and(|t| now_ms.saturating_sub(t) >= config.idle_bound_ms);
            waiting |= waited >= STILL_MS;
            let inside = v.s_m >= path.entry_m && !e.through;
            let slow = now_ms.saturating_sub(e.first_seen_ms) >= config.approach_bound_ms;
            let starved = waited >= if inside { config.box_wait_bound_ms } else { config.wait_bound_ms };
            if idled || starved || slow {
                e.fallback = true;
                self.stats.entries += 1;
                if idled {
                    self.stats.entries_idle += 1;
                } else if starved {
                    self.stats.entries_waiting += 1;
                } else {
                    self.stats.entries_slow += 1;
                }
            }
        }
        // Junction-wide: the clock runs while somebody waits and nobody gets through.
        self.stall_since_ms = match (waiting, crossed, self.stall_since_ms) {
            (false, _, _) | (true, true, _) => None,
            (true, false, None) => Some(now_ms),
            (true, false, Some(since)) => Some(since),
        };
        if self.stall_since_ms.is_some_and(|since| now_ms.saturating_sub(since) >= config.stall_bound_ms) {
            self.stats.junction_stalls += 1;
            self.stall_since_ms = None;
            for e in self.entries.iter_mut() {
                if !e.fallback && now_ms.saturating_sub(e.anchor_ms) >= STILL_MS {
                    e.fallback = true;
                    self.stats.entries += 1;
                    self.stats.entries_stall += 1;
                }
            }
        }
    }

    /// Whether something the scene shows keeps the vehicle in `slot` from moving: a same-lane leader within
    /// `free_gap_m`, or a vehicle of another approach it conflicts with that is past its stop line (and not
    /// through), or moving within [`OBSTRUCTION_RANGE_M`] of their conflict point.
    fn obstructed<const E: usize>(&self, map: &IntersectionMap, graph: &Graph<N, E>, slot: usize) -> bool {
        let nodes = graph.nodes();
        let Some(v) = nodes.get(slot).map(|n| &n.vehicle) else { return false };
        let led = graph.edges().iter().any(|e| {
            e.target as usize == slot
                && e.relation.kind() == RelationKind::SameLane
                && nodes
                    .get(e.source as usize)
                    .and_then(|leader| lane_gap(map, &leader.vehicle, v))
                    .is_some_and(|gap| gap < self.config.free_gap_m)
        });
        led || nodes.iter().enumerate().any(|(o, other)| {
            let other = &other.vehicle;
            if o == slot || !self.conflicts(map, v, other) {
                return false;
            }
            let Some(path) = map.path(other.path) else { return false };
            let in_box = other.s_m >= path.entry_m;
            let near = map.conflict(other.path, v.path).is_some_and(|(s, _)| s - other.s_m <= OBSTRUCTION_RANGE_M);
            in_box || (near && other.speed_mps >= OBSTRUCTION_MPS)
        })
    }

    /// Steps 1 and 2 of the rule, and who is concerned: each slot's role.
    fn roles<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        entry_of: &[Option<usize>; N],
    ) -> [Role; N] {
        let nodes = graph.nodes();
        let n = nodes.len().min(N);
        let entry = |slot: usize| entry_of[slot].and_then(|k| self.entries.get(k));
        let mut roles = [Role::Policy; N];
        // Slots that hold their path (occupying, granted) or claim it (reserving), for the conflict test.
        let mut holds = [false; N];
        let mut granted = [false; N];
        let mut occupying = [false; N];
        let mut before_line = [false; N];
        for slot in 0..n {
            let v = &nodes[slot].vehicle;
            let Some(path) = map.path(v.path) else { continue };
            let through = v.s_m - VEHICLE_LENGTH_M >= path.exit_m;
            let to_line = path.entry_m - v.s_m;
            // A vehicle at rest before the line can always stop there.
            let can_stop = v.speed_mps * v.speed_mps / (2.0 * self.config.stop_decel_mps2) <= to_line;
            before_line[slot] = to_line > 0.0 && !through;
            occupying[slot] = !through && (to_line <= 0.0 || !can_stop);
            holds[slot] = occupying[slot];
        }
        // Requesting fallback vehicles before the line, by (request time, id): insertion sort, N is small.
        let mut order = [0u8; N];
        let mut count = 0;
        for slot in 0..n {
            let Some(e) = entry(slot) else { continue };
            let Some(t) = e.requested_ms.filter(|_| e.fallback && before_line[slot] && !occupying[slot]) else {
                continue;
            };
            let key = (t, e.id);
            let mut k = count;
            while k > 0 && entry(order[k - 1] as usize).and_then(|o| o.requested_ms.map(|r| (r, o.id))) > Some(key) {
                order[k] = order[k - 1];
                k -= 1;
            }
            order[k] = slot as u8;
            count += 1;
        }
        let mut reserving = [false; N];
        for &slot in &order[..count] {
            let slot = slot as usize;
            let v = &nodes[slot].vehicle;
            let Some(path) = map.path(v.path) else { continue };
            // Someone of the same approach between it and the line, not going: it follows, and claims nothing.
            let behind_waiting = (0..n).any(|o| {
                o != slot
                    && before_line[o]
                    && !granted[o]
                    && !occupying[o]
                    && map.path(nodes[o].vehicle.path).is_some_and(|p| p.approach == path.approach)
                    && nodes[o].vehicle.s_m > v.s_m
            });
            if behind_waiting {
                continue;
            }
            let blocked = (0..n).any(|o| holds[o] && o != slot && self.conflicts(map, v, &nodes[o].vehicle));
            let to_line = path.entry_m - v.s_m;
            let speed = v.speed_mps.max(0.0);
            let commit =
                speed * speed / (2.0 * self.config.comfort_decel_mps2) + COMMIT_REACTION_S * speed + COMMIT_MIN_M;
            if !blocked && to_line <= commit {
                granted[slot] = true;
            } else {
                reserving[slot] = true;
            }
            holds[slot] = true;
        }
        for slot in 0..n {
            let fallback = entry(slot).is_some_and(|e| e.fallback);
            let v = &nodes[slot].vehicle;
            roles[slot] = if fallback {
                if granted[slot] || occupying[slot] {
                    Role::Go
                } else if before_line[slot] {
                    Role::Stop
                } else {
                    Role::Go
                }
            } else if before_line[slot]
                && !occupying[slot]
                && (0..n).any(|o| {
                    (granted[o] || reserving[o]) && entry(o).is_some_and(|e| e.fallback) && {
                        let other = &nodes[o].vehicle;
                        self.conflicts(map, v, other)
                    }
                })
            {
                Role::Stop
            } else {
                Role::Policy
            };
        }
        roles
    }

    /// Whether `a` and `b`, of different approaches, share a conflict point neither has cleared: its rear is
    /// not yet the shield's zone radius past it (at a shallow crossing the bodies overlap well beyond the
    /// centre-line point).
    fn conflicts(&self, map: &IntersectionMap, a: &Vehicle, b: &Vehicle) -> bool {
        let same_approach = match (map.path(a.path), map.path(b.path)) {
            (Some(pa), Some(pb)) => pa.approach == pb.approach,
            _ => return false,
        };
        if same_approach || a.path == b.path {
            return false;
        }
        let Some(point) = map.conflict_point(a.path, b.path) else { return false };
        let (sa, sb) = if point.path_a == a.path { (point.s_a_m, point.s_b_m) } else { (point.s_b_m, point.s_a_m) };
        let radius = self.zone.zone_radius_m(point);
        let cleared = |v: &Vehicle, s: f32| v.s_m - VEHICLE_LENGTH_M > s + radius;
        !cleared(a, sa) && !cleared(b, sb)
    }

    /// Free-road acceleration, at most an IDM term behind each same-lane leader of `slot`.
    fn drive<const E: usize>(&self, map: &IntersectionMap, graph: &Graph<N, E>, slot: usize) -> f32 {
        let nodes = graph.nodes();
        let Some(v) = nodes.get(slot).map(|n| &n.vehicle) else { return 0.0 };
        let v_lim = map.speed_limit_mps().max(0.1);
        let speed = v.speed_mps.max(0.0);
        let a = self.config.accel_mps2;
        let ratio = speed / v_lim;
        let mut accel = a * (1.0 - (ratio * ratio) * (ratio * ratio));
        for e in graph.edges().iter().filter(|e| e.target as usize == slot) {
            if e.relation.kind() != RelationKind::SameLane {
                continue;
            }
            let Some(leader) = nodes.get(e.source as usize).map(|n| &n.vehicle) else { continue };
            let Some(gap) = lane_gap(map, leader, v) else { continue };
            let b = self.config.comfort_decel_mps2;
            let closing = speed * (speed - leader.speed_mps.max(0.0)) / (2.0 * libm::sqrtf(a * b));
            let desired = IDM_S0_M + (speed * IDM_T_S + closing).max(0.0);
            let term = desired / gap.max(0.1);
            accel = accel.min(a * (1.0 - (ratio * ratio) * (ratio * ratio) - term * term));
        }
        accel
    }

    /// [`Liveness::drive`], braking so as to stop [`STOP_MARGIN_M`] before the stop line once comfortable
    /// braking is needed for it.
    fn stop_at_line<const E: usize>(
        &self,
        map: &IntersectionMap,
        graph: &Graph<N, E>,
        slot: usize,
        v: &Vehicle,
    ) -> f32 {
        let drive = self.drive(map, graph, slot);
        let Some(path) = map.path(v.path) else { return drive };
        let room = path.entry_m - STOP_MARGIN_M - v.s_m;
        let speed = v.speed_mps.max(0.0);
        let needed = speed * speed / (2.0 * room.max(0.05));
        if room < 0.5 || needed >= self.config.comfort_decel_mps2 { drive.min(-needed) } else { drive }
    }
}

/// Bumper-to-bumper gap from `follower` to `leader` along the lane they share, m (`None`: no shared lane).
fn lane_gap(map: &IntersectionMap, leader: &Vehicle, follower: &Vehicle) -> Option<f32> {
    let lane = shared_lane(map, leader, follower)?;
    Some((leader.s_m - lane.offset_leader_m) - (follower.s_m - lane.offset_follower_m) - VEHICLE_LENGTH_M)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::paper_paths;
    use crate::message::Powertrain;

    type G = Graph<8, 56>;

    /// Vehicle `id` at `s` along `path` of the paper map at `speed`, at its true pose.
    fn vehicle(id: u32, path: u8, s_m: f32, speed_mps: f32) -> Vehicle {
        let (xy_m, heading_rad) = paper_paths()[path as usize].pose_at(s_m);
        Vehicle { id, path, s_m, xy_m, heading_rad, speed_mps, accel_mps2: 0.0, powertrain: Powertrain::Petrol }
    }

    fn slot_of(g: &G, id: u32) -> usize {
        g.nodes().iter().position(|n| n.vehicle.id == id).unwrap()
    }

    fn watcher(config: LivenessConfig) -> Liveness<8> {
        Liveness::new(config, ShieldConfig::new(13.89, -5.0, 5.0))
    }

    /// Ticks `liveness` every 100 ms from `from_ms` to `to_ms` (inclusive) over a scene that does not move,
    /// the policy proposing `policy` for everybody; the proposals after the last tick.
    fn run(
        liveness: &mut Liveness<8>,
        map: &IntersectionMap,
        vehicles: &[Vehicle],
        policy: f32,
        (from_ms, to_ms): (u64, u64),
    ) -> [f32; 8] {
        let mut g = G::new();
        g.build(map, vehicles, 0.5).unwrap();
        let mut proposed = [policy; 8];
        for t in (from_ms..=to_ms).step_by(100) {
            proposed = [policy; 8];
            liveness.apply(map, &g, t, &mut proposed);
        }
        proposed
    }

    #[test]
    fn a_vehicle_held_idle_on_a_free_road_is_taken_over_after_the_idle_bound() {
        let map = IntersectionMap::paper();
        let mut live = watcher(LivenessConfig::default());
        let parked = [vehicle(1, 1, 60.0, 0.0)];
        let bound = LivenessConfig::default().idle_bound_ms;
        let before = run(&mut live, &map, &parked, -5.0, (0, bound - 100));
        assert_eq!(before[0], -5.0, "the policy's until the bound");
        assert!(!live.in_fallback(1));
        let after = run(&mut live, &map, &parked, -5.0, (bound, bound));
        assert!(live.in_fallback(1));
        assert!(after[0] > 1.0, "a parked vehicle far from the line is told to drive: {}", after[0]);
        let s = live.stats();
        assert_eq!((s.entries, s.entries_idle, s.vehicle_steps, s.concerned_steps), (1, 1, 1, 0));
        // It stays in the fallback while it is in the graph, and leaves it with the graph.
        run(&mut live, &map, &parked, -5.0, (bound + 100, bound + 5000));
        assert!(live.in_fallback(1));
        run(&mut live, &map, &[], -5.0, (bound + 5100, bound + 5100));
        assert!(!live.in_fallback(1) && live.active() == 0);
        assert_eq!(live.stats().entries, 1);
    }

    #[test]
    fn a_vehicle_that_keeps_moving_is_left_to_the_policy() {
        let map = IntersectionMap::paper();
        let mut live = watcher(LivenessConfig::default());
        let mut g = G::new();
        // 200 s at 1 m/s: it advances `progress_m` every 5 s, never idle, never waiting long.
        for t in 0..1200u64 {
            let v = vehicle(1, 1, 10.0 + t as f32 * 0.1, 1.0);
            g.build(&map, &[v], 0.5).unwrap();
            let mut proposed = [0.0; 8];
            assert_eq!(live.apply(&map, &g, t * 100, &mut proposed), 0);
        }
        assert_eq!(live.stats(), LivenessStats::default());
    }

    #[test]
    fn crawling_too_long_or_waiting_behind_a_leader_takes_vehicles_over_at_their_bounds() {
        let map = IntersectionMap::paper();
        let config = LivenessConfig { stall_bound_ms: u64::MAX, ..LivenessConfig::default() };
        let mut live = watcher(config);
        // Leader at rest 2 m past the follower's front (gap < free_gap): the follower is obstructed, the
        // leader idle on a free road.
        let queue = [vehicle(1, 1, 60.0, 0.0), vehicle(2, 1, 53.0, 0.0)];
        run(&mut live, &map, &queue, 0.0, (0, config.wait_bound_ms - 100));
        assert!(live.in_fallback(1) && !live.in_fallback(2));
        run(&mut live, &map, &queue, 0.0, (config.wait_bound_ms, config.wait_bound_ms));
        assert!(live.in_fallback(2), "waited the wait bound behind its leader");
        let s = live.stats();
        assert_eq!((s.entries, s.entries_idle, s.entries_waiting), (2, 1, 1));
        // Inside the box the bound is shorter: a vehicle there held at 0.3 m/s by a crossing one in front.
        let mut live = watcher(config);
        let point = map.conflict(4, 1).unwrap();
        let in_box = [vehicle(3, 1, point.1 - 1.0, 0.3), vehicle(4, 4, point.0, 2.0)];
        run(&mut live, &map, &in_box, 0.0, (0, config.box_wait_bound_ms - 100));
        assert!(!live.in_fallback(3));
        run(&mut live, &map, &in_box, 0.0, (config.box_wait_bound_ms, config.box_wait_bound_ms));
        assert!(live.in_fallback(3));
    }

    #[test]
    fn a_junction_where_vehicles_wait_and_nobody_crosses_is_taken_over_at_once() {
        let map = IntersectionMap::paper();
        let config = LivenessConfig {
            idle_bound_ms: u64::MAX,
            wait_bound_ms: u64::MAX,
            box_wait_bound_ms: u64::MAX,
            ..LivenessConfig::default()
        };
        let mut live = watcher(config);
        // Two queues of two at rest.
        let scene =
            [vehicle(1, 1, 95.0, 0.0), vehicle(2, 1, 88.0, 0.0), vehicle(3, 4, 95.0, 0.0), vehicle(4, 4, 88.0, 0.0)];
        // The clock starts once they have waited STILL_MS.
        run(&mut live, &map, &scene, 0.0, (0, STILL_MS + config.stall_bound_ms - 100));
        assert_eq!(live.stats().junction_stalls, 0);
        run(&mut live, &map, &scene, 0.0, (STILL_MS + config.stall_bound_ms, STILL_MS + config.stall_bound_ms));
        let s = live.stats();
        assert_eq!((s.junction_stalls, s.entries, s.entries_stall), (1, 4, 4));
        assert_eq!(live.active(), 4);
    }

    #[test]
    fn the_earliest_request_goes_first_and_a_conflicting_later_one_waits() {
        let map = IntersectionMap::paper();
        let config = LivenessConfig { idle_bound_ms: 0, ..LivenessConfig::default() };
        let mut live = watcher(config);
        // Path 1 (south, straight) and path 4 (east, straight) cross; both stand where a vehicle told to stop
        // at the line stops (within 0.5 m of `STOP_MARGIN_M` before it).
        let (a, b) = (vehicle(1, 1, 98.8, 0.0), vehicle(2, 4, 98.8, 0.0));
        assert!(map.conflict(1, 4).is_some());
        run(&mut live, &map, &[a], 0.0, (0, 0)); // 1 requests at 0
        let out = run(&mut live, &map, &[a, b], 0.0, (100, 200)); // 2 at 100
        assert!(live.in_fallback(1) && live.in_fallback(2));
        let mut g = G::new();
        g.build(&map, &[a, b], 0.5).unwrap();
        assert!(out[slot_of(&g, 1)] > 1.0, "the first request drives: {}", out[slot_of(&g, 1)]);
        assert!(out[slot_of(&g, 2)] <= 0.0, "the later one holds at its line: {}", out[slot_of(&g, 2)]);
        // The same with the requests the other way round.
        let mut live = watcher(config);
        run(&mut live, &map, &[b], 0.0, (0, 0));
        let out = run(&mut live, &map, &[a, b], 0.0, (100, 200));
        assert!(out[slot_of(&g, 2)] > 1.0 && out[slot_of(&g, 1)] <= 0.0);
        // A vehicle of another approach whose movement does not conflict with path 1 is granted alongside.
        let free = (3..12u8).find(|&p| map.conflict(p, 1).is_none()).expect("a movement that misses path 1");
        let c = vehicle(3, free, 98.8, 0.0);
        let mut live = watcher(config);
        run(&mut live, &map, &[a], 0.0, (0, 0));
        let out = run(&mut live, &map, &[a, c], 0.0, (100, 200));
        g.build(&map, &[a, c], 0.5).unwrap();
        assert!(out[slot_of(&g, 1)] > 1.0 && out[slot_of(&g, 3)] > 1.0, "{out:?}");
    }

    #[test]
    fn a_policy_driven_vehicle_that_would_cut_across_a_reserved_path_is_told_to_stop() {
        let map = IntersectionMap::paper();
        let config = LivenessConfig { idle_bound_ms: 0, ..LivenessConfig::default() };
        let mut live = watcher(config);
        // A fallback vehicle at its line, a moving one of a crossing path 40 m out (the policy: full throttle).
        let waiting = vehicle(1, 1, 98.8, 0.0);
        let mut g = G::new();
        g.build(&map, &[waiting], 0.5).unwrap();
        live.apply(&map, &g, 0, &mut [0.0; 8]);
        assert!(live.in_fallback(1));
        let coming = vehicle(2, 4, 60.0, 8.0);
        g.build(&map, &[waiting, coming], 0.5).unwrap();
        let mut proposed = [5.0; 8];
        assert_eq!(live.apply(&map, &g, 100, &mut proposed), 2);
        assert!(proposed[slot_of(&g, 2)] < 5.0, "the coming vehicle is no longer the policy's");
        assert!(!live.in_fallback(2));
        assert_eq!(live.stats().concerned_steps, 1);
        // One that can no longer stop before its line is not held (it occupies its path).
        let committed = vehicle(2, 4, 97.0, 13.0);
        g.build(&map, &[waiting, committed], 0.5).unwrap();
        let mut proposed = [5.0; 8];
        live.apply(&map, &g, 200, &mut proposed);
        assert_eq!(proposed[slot_of(&g, 2)], 5.0);
        assert!(proposed[slot_of(&g, 1)] <= 0.0, "the fallback vehicle waits for it");
    }

    #[test]
    fn off_it_writes_nothing_and_remembers_nothing() {
        let map = IntersectionMap::paper();
        let mut live = watcher(LivenessConfig { enabled: false, ..LivenessConfig::default() });
        let out = run(&mut live, &map, &[vehicle(1, 1, 60.0, 0.0)], -5.0, (0, 600_000));
        assert_eq!(out[0], -5.0);
        assert_eq!((live.stats(), live.active()), (LivenessStats::default(), 0));
    }

    #[test]
    fn fallback_proposals_stay_within_the_bounds_and_follow_the_leader() {
        let map = IntersectionMap::paper();
        let mut live = Liveness::<8>::new(
            LivenessConfig { idle_bound_ms: 0, ..LivenessConfig::default() },
            ShieldConfig::new(13.89, -1.0, 1.0),
        );
        // A fast follower closing on a slow leader in the fallback: IDM brakes it, clamped to −1.
        let scene = [vehicle(1, 1, 40.0, 0.3), vehicle(2, 1, 30.0, 13.0)];
        let out = run(&mut live, &map, &scene, 0.0, (0, 0));
        assert!(live.in_fallback(1));
        let mut g = G::new();
        g.build(&map, &scene, 0.5).unwrap();
        for (slot, node) in g.nodes().iter().enumerate() {
            assert!((-1.0..=1.0).contains(&out[slot]), "{} {}", node.vehicle.id, out[slot]);
        }
    }
}
