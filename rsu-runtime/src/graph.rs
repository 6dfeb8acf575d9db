//! The typed vehicle graph of the paper (Sec. 2.2 and 3.1): one node per vehicle with features
//! `[s, v, ã, k]`, directed edges of 8 relations `{same lane, crossing} × {pp, pe, ep, ee}` with features
//! `[1/d, χ/π]`. Every rule and normalisation is written down in `onnx/README.md`; this module is its one
//! implementation.
//!
//! Capacities are const generics: `N` vehicles and `E` edges (`E ≥ N·(N−1)` is checked at compile time,
//! so edge insertion never fails). Nothing allocates.

use heapless::Vec;

use crate::map::IntersectionMap;
use crate::message::{Powertrain, VehicleReport, wrap_angle};

/// Vehicle slots of the exported model.
pub const N_MAX: usize = 32;
/// Edge capacity that fits every pair of `N_MAX` vehicles.
pub const E_MAX: usize = N_MAX * (N_MAX - 1);
/// Number of relations.
pub const RELATIONS: usize = 8;
/// Node feature width `[s, v, ã, k]`.
pub const NODE_FEATURES: usize = 4;
/// Edge feature width `[1/d, χ/π]`.
pub const EDGE_FEATURES: usize = 2;

/// Position normalisation, m.
pub const POSITION_SCALE_M: f32 = 100.0;
/// Acceleration normalisation, m/s².
pub const ACCEL_SCALE_MPS2: f32 = 5.0;
/// Vehicle length assumed for clearing conflict points, m (the 5 m × 2 m footprint of the paper).
pub const VEHICLE_LENGTH_M: f32 = 5.0;
/// Footprint half-length, m (Mahalanobis covariance along the heading).
pub const FOOTPRINT_HALF_LENGTH_M: f32 = 2.5;
/// Footprint half-width, m (Mahalanobis covariance across the heading).
pub const FOOTPRINT_HALF_WIDTH_M: f32 = 1.0;
/// How far into the junction two movements from one approach lane still overlap, m: their centre-lines are
/// less than a car width (2 m) apart for the first ≈ 5 m of a right turn (radius 5.6 m) and ≈ 6 m of a left
/// turn (radius 8.8 m), so the follower keeps following its leader until then.
pub const DIVERGE_M: f32 = 6.0;
/// Added to the squared Mahalanobis distance so that `1/d` stays finite (≤ 10) for coincident vehicles.
pub const MAHALANOBIS_EPSILON: f32 = 0.01;

/// The RSU graph at the model's capacity.
pub type RsuGraph = Graph<N_MAX, E_MAX>;

/// Relation family of an edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum RelationKind {
    /// Leader → follower on one physical lane.
    SameLane = 0,
    /// Both ways between vehicles with a shared conflict point ahead.
    Crossing = 1,
}

/// Relation id `r = 4·kind + 2·k(source) + k(target)` (see `onnx/README.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Relation(pub u8);

impl Relation {
    /// The relation of an edge of `kind` from a `source` to a `target` powertrain.
    pub fn new(kind: RelationKind, source: Powertrain, target: Powertrain) -> Self {
        Relation(4 * kind as u8 + 2 * fuel_bit(source) + fuel_bit(target))
    }

    /// Same lane or crossing.
    pub fn kind(self) -> RelationKind {
        if self.0 >= 4 { RelationKind::Crossing } else { RelationKind::SameLane }
    }
}

fn fuel_bit(p: Powertrain) -> u8 {
    match p {
        Powertrain::Petrol => 0,
        Powertrain::Electric => 1,
    }
}

/// A vehicle as the graph sees it: a validated report on a known path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vehicle {
    /// Identifier.
    pub id: u32,
    /// Path id in the map.
    pub path: u8,
    /// Front position along the path, m.
    pub s_m: f32,
    /// Front-bumper position in the intersection frame, m.
    pub xy_m: [f32; 2],
    /// Heading, radians from +x counter-clockwise.
    pub heading_rad: f32,
    /// Speed, m/s.
    pub speed_mps: f32,
    /// Measured acceleration, m/s².
    pub accel_mps2: f32,
    /// Powertrain.
    pub powertrain: Powertrain,
}

impl Vehicle {
    /// Takes over a report's values (the report should have passed [`VehicleReport::validate`]).
    pub fn from_report(r: &VehicleReport) -> Self {
        Self {
            id: r.vehicle_id,
            path: r.path,
            s_m: r.position_m,
            xy_m: [r.x_m, r.y_m],
            heading_rad: r.heading_rad,
            speed_mps: r.speed_mps,
            accel_mps2: r.accel_mps2,
            powertrain: r.powertrain,
        }
    }
}

/// A node: the vehicle and its normalised features.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Node {
    /// The vehicle.
    pub vehicle: Vehicle,
    /// `[s, v, ã, k]`.
    pub features: [f32; NODE_FEATURES],
}

/// A directed edge `source → target` (the target aggregates the source's message).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Edge {
    /// Source node index.
    pub source: u8,
    /// Target node index.
    pub target: u8,
    /// Relation.
    pub relation: Relation,
    /// `[1/d, χ/π]` in the target's frame.
    pub features: [f32; EDGE_FEATURES],
}

/// Why a graph could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GraphError {
    /// More vehicles than `N`; use [`select_nearest`] first.
    TooManyVehicles,
    /// A vehicle's path is not in the map.
    UnknownPath {
        /// The vehicle.
        vehicle_id: u32,
    },
    /// Two vehicles with one id.
    DuplicateVehicle {
        /// The id.
        vehicle_id: u32,
    },
    /// ω outside [0, 1] or NaN.
    Omega,
}

impl core::fmt::Display for GraphError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            GraphError::TooManyVehicles => write!(f, "more vehicles than graph capacity"),
            GraphError::UnknownPath { vehicle_id } => write!(f, "vehicle {vehicle_id} is on a path the map lacks"),
            GraphError::DuplicateVehicle { vehicle_id } => write!(f, "vehicle id {vehicle_id} appears twice"),
            GraphError::Omega => write!(f, "omega must lie in [0, 1]"),
        }
    }
}

impl core::error::Error for GraphError {}

/// The typed graph, nodes in ascending vehicle id, edges sorted by (target, relation, source).
#[derive(Clone, Debug)]
pub struct Graph<const N: usize, const E: usize> {
    nodes: Vec<Node, N>,
    edges: Vec<Edge, E>,
    omega: f32,
}

impl<const N: usize, const E: usize> Default for Graph<N, E> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize, const E: usize> Graph<N, E> {
    const CAPACITY_OK: () = assert!(E >= N * N.saturating_sub(1) && N <= 255, "E must hold every ordered pair");

    /// An empty graph with ω = 0.5.
    pub const fn new() -> Self {
        #[allow(clippy::let_unit_value)]
        let () = Self::CAPACITY_OK;
        Self { nodes: Vec::new(), edges: Vec::new(), omega: 0.5 }
    }

    /// Nodes in slot order.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// Edges sorted by (target, relation, source): the incoming edges of one relation are contiguous.
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// The trade-off weight.
    pub fn omega(&self) -> f32 {
        self.omega
    }

    /// Removes every node and edge.
    pub fn clear(&mut self) {
        self.nodes.clear();
        self.edges.clear();
    }

    /// Rebuilds the graph from `vehicles` (at most `N`, any order); on an error the graph is left empty.
    ///
    /// # Example
    ///
    /// Vehicles 1 and 3 behind each other on path 1 (south, straight), vehicle 2 on path 4 (east, straight),
    /// all before their stop lines (the approaches are 100 m long): one same-lane edge, leader to follower,
    /// and crossing edges both ways between each of them and vehicle 2.
    ///
    /// ```
    /// use rsu_runtime::graph::{Graph, GraphError, Relation, RelationKind, Vehicle};
    /// use rsu_runtime::map::{IntersectionMap, paper_paths};
    /// use rsu_runtime::message::Powertrain;
    ///
    /// # fn main() -> Result<(), GraphError> {
    /// let map = IntersectionMap::paper();
    /// let vehicle = |id, path: u8, s_m, powertrain| {
    ///     let (xy_m, heading_rad) = paper_paths()[path as usize].pose_at(s_m);
    ///     Vehicle { id, path, s_m, xy_m, heading_rad, speed_mps: 10.0, accel_mps2: 0.0, powertrain }
    /// };
    /// let vehicles = [
    ///     vehicle(2, 4, 80.0, Powertrain::Electric),
    ///     vehicle(1, 1, 90.0, Powertrain::Petrol),
    ///     vehicle(3, 1, 70.0, Powertrain::Electric),
    /// ];
    ///
    /// let mut graph: Graph<8, 56> = Graph::new();
    /// graph.build(&map, &vehicles, 0.3)?;
    /// let first = &graph.nodes()[0]; // slots in ascending id
    /// assert_eq!(first.vehicle.id, 1);
    /// assert_eq!(first.features, [-0.1, 10.0 / map.speed_limit_mps(), 0.0, 0.0]); // [s, v, ã, k]
    /// let kinds = graph.edges().iter().map(|e| e.relation.kind());
    /// assert_eq!(kinds.filter(|&k| k == RelationKind::SameLane).count(), 1);
    /// assert_eq!(graph.edges().len(), 5);
    /// // Edges are sorted by target: first the one into vehicle 1 (petrol) from vehicle 2 (electric).
    /// let edge = graph.edges()[0];
    /// assert_eq!((edge.source, edge.target), (1, 0));
    /// assert_eq!(edge.relation, Relation::new(RelationKind::Crossing, Powertrain::Electric, Powertrain::Petrol));
    ///
    /// let lost = Vehicle { path: 200, ..vehicles[0] };
    /// assert_eq!(graph.build(&map, &[lost], 0.3), Err(GraphError::UnknownPath { vehicle_id: 2 }));
    /// assert!(graph.nodes().is_empty());
    /// # Ok(())
    /// # }
    /// ```
    pub fn build(&mut self, map: &IntersectionMap, vehicles: &[Vehicle], omega: f32) -> Result<(), GraphError> {
        self.clear();
        if !(0.0..=1.0).contains(&omega) {
            return Err(GraphError::Omega);
        }
        self.omega = omega;
        if vehicles.len() > N {
            return Err(GraphError::TooManyVehicles);
        }
        let speed_scale = map.speed_limit_mps();
        for v in vehicles {
            let Some(path) = map.path(v.path) else {
                self.clear();
                return Err(GraphError::UnknownPath { vehicle_id: v.id });
            };
            let features = [
                (v.s_m - path.entry_m) / POSITION_SCALE_M,
                v.speed_mps / speed_scale,
                (v.accel_mps2 / ACCEL_SCALE_MPS2).clamp(-1.0, 1.0),
                fuel_bit(v.powertrain) as f32,
            ];
            // Capacity was checked above.
            let _ = self.nodes.push(Node { vehicle: *v, features });
        }
        self.nodes.sort_unstable_by_key(|n| n.vehicle.id);
        if let Some(w) = self.nodes.windows(2).find(|w| w[0].vehicle.id == w[1].vehicle.id) {
            let vehicle_id = w[0].vehicle.id;
            self.nodes.clear();
            return Err(GraphError::DuplicateVehicle { vehicle_id });
        }
        for target in 0..self.nodes.len() {
            for source in 0..self.nodes.len() {
                if source == target {
                    continue;
                }
                let (src, dst) = (&self.nodes[source].vehicle, &self.nodes[target].vehicle);
                if let Some(kind) = relation_kind(map, src, dst) {
                    let edge = Edge {
                        source: source as u8,
                        target: target as u8,
                        relation: Relation::new(kind, src.powertrain, dst.powertrain),
                        features: edge_features(src, dst),
                    };
                    // E ≥ N·(N−1) holds at compile time, so this cannot fail.
                    let _ = self.edges.push(edge);
                }
            }
        }
        // Grouping by (target, relation) lets the native model aggregate one neighbourhood at a time.
        self.edges.sort_unstable_by_key(|e| (e.target, e.relation, e.source));
        Ok(())
    }
}

/// The relation of the edge `source → target`, if any (rules in `onnx/README.md`).
pub fn relation_kind(map: &IntersectionMap, source: &Vehicle, target: &Vehicle) -> Option<RelationKind> {
    let (ps, pt) = (map.path(source.path)?, map.path(target.path)?);
    if source.path != target.path
        && let Some((s_src, s_dst)) = map.conflict(source.path, target.path)
        && !cleared(source.s_m, s_src)
        && !cleared(target.s_m, s_dst)
    {
        return Some(RelationKind::Crossing);
    }
    // Same lane: the source must be the leader along the shared lane.
    let leads = |lead: f32, follow: f32| lead > follow || (lead == follow && source.id < target.id);
    let same_lane = if source.path == target.path {
        leads(source.s_m, target.s_m)
    } else if ps.approach == pt.approach {
        // Both still on the shared lane, which extends DIVERGE_M into the junction: the follower's front and
        // the leader's rear.
        target.s_m < pt.entry_m + DIVERGE_M
            && source.s_m - VEHICLE_LENGTH_M < ps.entry_m + DIVERGE_M
            && leads(source.s_m, target.s_m)
    } else if ps.exit == pt.exit {
        // The leader has merged (its rear is past the merge point); the follower is behind along the exit.
        source.s_m - VEHICLE_LENGTH_M >= ps.exit_m && leads(source.s_m - ps.exit_m, target.s_m - pt.exit_m)
    } else {
        false
    };
    same_lane.then_some(RelationKind::SameLane)
}

/// How two vehicles' path positions map onto the lane they share, if any: subtract `offset_*` from each one's
/// `s_m` to get positions along that lane. The same path or approach share it in path positions (an approach
/// only up to [`DIVERGE_M`] into the junction: `approach_only`); paths merging into one exit share the exit
/// lane, in positions past each one's `exit_m`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SharedLane {
    /// Offset of the leader's path position, m.
    pub offset_leader_m: f32,
    /// Offset of the follower's path position, m.
    pub offset_follower_m: f32,
    /// The shared lane is only their common approach.
    pub approach_only: bool,
}

/// The lane `leader` and `follower` share ([`SharedLane`]); `None` for unknown paths or paths that share none.
pub fn shared_lane(map: &IntersectionMap, leader: &Vehicle, follower: &Vehicle) -> Option<SharedLane> {
    let (pl, pf) = (map.path(leader.path)?, map.path(follower.path)?);
    let lane = |offset_leader_m, offset_follower_m, approach_only| {
        Some(SharedLane { offset_leader_m, offset_follower_m, approach_only })
    };
    if leader.path == follower.path {
        lane(0.0, 0.0, false)
    } else if pl.approach == pf.approach {
        lane(0.0, 0.0, true)
    } else if pl.exit == pf.exit {
        lane(pl.exit_m, pf.exit_m, false)
    } else {
        None
    }
}

/// A vehicle has cleared a point once its rear is past it.
fn cleared(front_s_m: f32, point_s_m: f32) -> bool {
    front_s_m - VEHICLE_LENGTH_M > point_s_m
}

/// `[1/d, χ/π]` of the edge `source → target`, in the target's frame.
pub fn edge_features(source: &Vehicle, target: &Vehicle) -> [f32; EDGE_FEATURES] {
    let dx = source.xy_m[0] - target.xy_m[0];
    let dy = source.xy_m[1] - target.xy_m[1];
    let (sin, cos) = libm::sincosf(target.heading_rad);
    // Rotate Δ by −φ into the target's heading frame.
    let along = cos * dx + sin * dy;
    let across = -sin * dx + cos * dy;
    let mahalanobis_sq = (along / FOOTPRINT_HALF_LENGTH_M) * (along / FOOTPRINT_HALF_LENGTH_M)
        + (across / FOOTPRINT_HALF_WIDTH_M) * (across / FOOTPRINT_HALF_WIDTH_M);
    let inverse_distance = 1.0 / libm::sqrtf(mahalanobis_sq + MAHALANOBIS_EPSILON);
    let bearing = if dx == 0.0 && dy == 0.0 { 0.0 } else { wrap_angle(libm::atan2f(dy, dx) - target.heading_rad) };
    [inverse_distance, bearing / core::f32::consts::PI]
}

/// Distance of a vehicle to the junction along its path: to the stop line while approaching, 0 inside,
/// past the exit afterwards. Unknown paths are infinitely far.
pub fn distance_to_junction(map: &IntersectionMap, v: &Vehicle) -> f32 {
    match map.path(v.path) {
        None => f32::INFINITY,
        Some(p) if v.s_m < p.entry_m => p.entry_m - v.s_m,
        Some(p) if v.s_m <= p.exit_m => 0.0,
        Some(p) => v.s_m - p.exit_m,
    }
}

/// Keeps the `K` vehicles nearest the junction (ties by id) in `kept`, pushing the ids of the rest into
/// `dropped`. Deterministic for any input order.
pub fn select_nearest<const K: usize, const D: usize>(
    map: &IntersectionMap,
    vehicles: &[Vehicle],
    kept: &mut Vec<Vehicle, K>,
    dropped: &mut Vec<u32, D>,
) {
    kept.clear();
    for v in vehicles {
        let key = (distance_to_junction(map, v), v.id);
        let closer = |w: &Vehicle| {
            let other = (distance_to_junction(map, w), w.id);
            key.0 < other.0 || (key.0 == other.0 && key.1 < other.1)
        };
        if kept.len() < K {
            let _ = kept.push(*v);
            continue;
        }
        // Replace the farthest kept vehicle if this one is closer.
        let farthest = (0..kept.len()).max_by(|&a, &b| {
            let ka = (distance_to_junction(map, &kept[a]), kept[a].id);
            let kb = (distance_to_junction(map, &kept[b]), kept[b].id);
            ka.partial_cmp(&kb).unwrap_or(core::cmp::Ordering::Equal)
        });
        match farthest {
            Some(f) if closer(&kept[f]) => {
                let _ = dropped.push(kept[f].id);
                kept[f] = *v;
            }
            _ => {
                let _ = dropped.push(v.id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f32::consts::{FRAC_PI_2, PI};

    type G = Graph<8, 56>;

    /// A vehicle on `path` at `s`, placed on the map's centre-line geometry by hand where tests need it.
    fn vehicle(id: u32, path: u8, s_m: f32, xy_m: [f32; 2], heading_rad: f32, powertrain: Powertrain) -> Vehicle {
        Vehicle { id, path, s_m, xy_m, heading_rad, speed_mps: 10.0, accel_mps2: 0.0, powertrain }
    }

    #[test]
    fn two_vehicle_crossing_scene_has_hand_computed_features() {
        let map = IntersectionMap::paper();
        // Path 1: south→north straight at x = 1.6, heading +y. Path 4: east→west straight at y = 1.6, heading −x.
        // Vehicle a 10 m before its stop line: (1.6, −17.2); vehicle b 20 m before its stop line: (27.2, 1.6).
        let a = vehicle(1, 1, 90.0, [1.6, -17.2], FRAC_PI_2, Powertrain::Petrol);
        let b = vehicle(2, 4, 80.0, [27.2, 1.6], PI, Powertrain::Electric);
        let mut g = G::new();
        g.build(&map, &[b, a], 0.3).unwrap();
        assert_eq!(g.nodes()[0].vehicle.id, 1, "slots in ascending id");
        assert_eq!(g.edges().len(), 2, "crossing both ways");
        // Edge b → a (target a, heading +y): Δ = (25.6, 18.8); along = 18.8, across = −25.6.
        let e_ba = g.edges().iter().find(|e| e.target == 0).unwrap();
        assert_eq!(e_ba.relation, Relation(4 + 2)); // crossing, source electric, target petrol = ep
        let d2 = (18.8f32 / 2.5).powi(2) + 25.6f32.powi(2);
        assert!((e_ba.features[0] - 1.0 / (d2 + 0.01).sqrt()).abs() < 1e-6);
        // Bearing: atan2(18.8, 25.6) − π/2 = −0.6333 rad.
        let chi = (18.8f32).atan2(25.6) - FRAC_PI_2;
        assert!((e_ba.features[1] - chi / PI).abs() < 1e-6, "{}", e_ba.features[1]);
        // Edge a → b (target b, heading −x): Δ = (−25.6, −18.8); along = 25.6, across = 18.8.
        let e_ab = g.edges().iter().find(|e| e.target == 1).unwrap();
        assert_eq!(e_ab.relation, Relation(4 + 1)); // crossing pe
        let d2 = (25.6f32 / 2.5).powi(2) + 18.8f32.powi(2);
        assert!((e_ab.features[0] - 1.0 / (d2 + 0.01).sqrt()).abs() < 1e-6);
        let chi = wrap_angle((-18.8f32).atan2(-25.6) - PI);
        assert!((e_ab.features[1] - chi / PI).abs() < 1e-6);
        // Node features of a: s = (90 − 100)/100, v = 10/13.89, ã = 0, k = 0.
        let f = g.nodes()[0].features;
        assert!((f[0] + 0.1).abs() < 1e-6 && (f[1] - 10.0 / 13.89).abs() < 1e-6 && f[2] == 0.0 && f[3] == 0.0);
        assert_eq!(g.nodes()[1].features[3], 1.0);
    }

    #[test]
    fn crossing_ends_once_one_vehicle_has_cleared_the_point() {
        let map = IntersectionMap::paper();
        let (s_a, _) = map.conflict(1, 4).unwrap();
        let b = vehicle(2, 4, 80.0, [27.2, 1.6], PI, Powertrain::Petrol);
        let rear_on_point = vehicle(1, 1, s_a + VEHICLE_LENGTH_M, [1.6, 6.6], FRAC_PI_2, Powertrain::Petrol);
        let mut g = G::new();
        g.build(&map, &[rear_on_point, b], 0.5).unwrap();
        assert_eq!(g.edges().len(), 2, "rear exactly on the point has not cleared it");
        let past = Vehicle { s_m: s_a + VEHICLE_LENGTH_M + 0.01, ..rear_on_point };
        g.build(&map, &[past, b], 0.5).unwrap();
        assert_eq!(g.edges().len(), 0);
    }

    #[test]
    fn same_path_gives_one_leader_to_follower_edge() {
        let map = IntersectionMap::paper();
        let leader = vehicle(5, 1, 95.0, [1.6, -12.2], FRAC_PI_2, Powertrain::Electric);
        let follower = vehicle(3, 1, 80.0, [1.6, -27.2], FRAC_PI_2, Powertrain::Petrol);
        let mut g = G::new();
        g.build(&map, &[leader, follower], 0.5).unwrap();
        assert_eq!(g.edges().len(), 1);
        let e = g.edges()[0];
        // Slot 0 = id 3 (follower), slot 1 = id 5 (leader): edge 1 → 0, same lane ep.
        assert_eq!((e.source, e.target, e.relation), (1, 0, Relation(2)));
        // Leader straight ahead: bearing 0, along 15 m: d = 6.
        assert!(e.features[1].abs() < 1e-6);
        assert!((e.features[0] - 1.0 / (36.0f32 + 0.01).sqrt()).abs() < 1e-6);
    }

    #[test]
    fn shared_approach_links_until_the_leader_enters_the_junction() {
        let map = IntersectionMap::paper();
        // Path 0 (south, right) leader and path 2 (south, left) follower on the same approach lane.
        let leader = vehicle(1, 0, 98.0, [1.6, -9.2], FRAC_PI_2, Powertrain::Petrol);
        let follower = vehicle(2, 2, 85.0, [1.6, -22.2], FRAC_PI_2, Powertrain::Petrol);
        let mut g = G::new();
        g.build(&map, &[leader, follower], 0.5).unwrap();
        assert_eq!(g.edges().len(), 1);
        assert_eq!(g.edges()[0].relation.kind(), RelationKind::SameLane);
        assert_eq!((g.edges()[0].source, g.edges()[0].target), (0, 1));
        // Just inside the junction the lanes still overlap.
        let entering = Vehicle { s_m: 100.0 + VEHICLE_LENGTH_M + 1.0, ..leader };
        g.build(&map, &[entering, follower], 0.5).unwrap();
        assert_eq!(g.edges().len(), 1);
        // Leader's rear past the divergence: the two movements have separated.
        let inside = Vehicle { s_m: 100.0 + DIVERGE_M + VEHICLE_LENGTH_M + 0.5, ..leader };
        g.build(&map, &[inside, follower], 0.5).unwrap();
        assert_eq!(g.edges().len(), 0);
    }

    #[test]
    fn merging_vehicles_cross_then_follow() {
        let map = IntersectionMap::paper();
        // Path 0 (south→east right) and path 10 (west→east straight) merge into exit arm 1.
        let (s0, s10) = map.conflict(0, 10).unwrap();
        let a = vehicle(1, 0, s0 - 3.0, [5.0, -3.0], 0.3, Powertrain::Petrol);
        let b = vehicle(2, 10, s10 - 20.0, [-12.0, -1.6], 0.0, Powertrain::Petrol);
        let mut g = G::new();
        g.build(&map, &[a, b], 0.5).unwrap();
        assert_eq!(g.edges().len(), 2);
        assert!(g.edges().iter().all(|e| e.relation.kind() == RelationKind::Crossing));
        // a merged (rear past the merge point): a leads b along the exit lane.
        let merged = Vehicle { s_m: s0 + 6.0, ..a };
        g.build(&map, &[merged, b], 0.5).unwrap();
        assert_eq!(g.edges().len(), 1);
        assert_eq!(g.edges()[0].relation.kind(), RelationKind::SameLane);
        assert_eq!((g.edges()[0].source, g.edges()[0].target), (0, 1));
    }

    #[test]
    fn coincident_vehicles_have_finite_features() {
        let a = vehicle(1, 1, 90.0, [1.0, 1.0], 0.0, Powertrain::Petrol);
        let f = edge_features(&a, &a);
        assert!((f[0] - 10.0).abs() < 1e-4 && f[1] == 0.0);
    }

    #[test]
    fn errors_are_typed() {
        let map = IntersectionMap::paper();
        let a = vehicle(1, 1, 90.0, [1.6, -17.2], FRAC_PI_2, Powertrain::Petrol);
        let mut g = G::new();
        assert_eq!(g.build(&map, &[a, a], 0.5), Err(GraphError::DuplicateVehicle { vehicle_id: 1 }));
        let b = Vehicle { id: 2, ..a };
        assert_eq!(g.build(&map, &[a, Vehicle { path: 12, ..b }], 0.5), Err(GraphError::UnknownPath { vehicle_id: 2 }));
        assert!(g.nodes().is_empty() && g.edges().is_empty(), "a failed build leaves the graph empty");
        assert_eq!(g.build(&map, &[a], f32::NAN), Err(GraphError::Omega));
        let many = [a; 9];
        assert_eq!(g.build(&map, &many, 0.5), Err(GraphError::TooManyVehicles));
    }

    #[test]
    fn selection_keeps_the_nearest_deterministically() {
        let map = IntersectionMap::paper();
        let mut vs: heapless::Vec<Vehicle, 40> = heapless::Vec::new();
        for i in 0..40u32 {
            let s = 100.0 - (i as f32) * 2.0; // id 0 is at the stop line, id 39 is 78 m away
            vs.push(vehicle(100 - i, (i % 12) as u8, s, [0.0, 0.0], 0.0, Powertrain::Petrol)).unwrap();
        }
        let mut kept: heapless::Vec<Vehicle, 32> = heapless::Vec::new();
        let mut dropped: heapless::Vec<u32, 64> = heapless::Vec::new();
        select_nearest(&map, &vs, &mut kept, &mut dropped);
        assert_eq!(kept.len(), 32);
        assert_eq!(dropped.len(), 8);
        let mut dropped_sorted = dropped.clone();
        dropped_sorted.sort_unstable();
        assert_eq!(&dropped_sorted[..], &[61, 62, 63, 64, 65, 66, 67, 68]);
        // The reversed order selects the same set.
        vs.reverse();
        let mut kept2: heapless::Vec<Vehicle, 32> = heapless::Vec::new();
        dropped.clear();
        select_nearest(&map, &vs, &mut kept2, &mut dropped);
        let mut a: heapless::Vec<u32, 32> = kept.iter().map(|v| v.id).collect();
        let mut b: heapless::Vec<u32, 32> = kept2.iter().map(|v| v.id).collect();
        a.sort_unstable();
        b.sort_unstable();
        assert_eq!(a, b);
    }
}
