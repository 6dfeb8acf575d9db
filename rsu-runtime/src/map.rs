//! The intersection map: movements (paths), where they enter and leave the junction, and their conflict
//! points.
//!
//! The RSU and the simulator must agree on geometry, so the map has one validated form,
//! [`IntersectionMap`], built either from the built-in scenario ([`IntersectionMap::paper`]) or from its
//! serialized wire form [`MapRepr`] (postcard), which `sim-harness` generates from the SUMO network.
//! Conflict points are computed once from path centre-lines ([`MapBuilder`]) by the same code for both.
//!
//! Positions along a path (`s`) are metres from the path's start, measured at the front bumper.

use heapless::Vec;
use serde::{Deserialize, Serialize};

/// Most movements a map can hold (a 4-way junction with three turns per approach has 12).
pub const MAX_PATHS: usize = 12;
/// Most conflict points (unordered path pairs; the 4-way map has 28).
pub const MAX_CONFLICTS: usize = 66;
/// Most points in one path centre-line given to [`MapBuilder`].
pub const MAX_POLYLINE_POINTS: usize = 64;
/// Marks "no conflict" in the pair table.
const NO_CONFLICT: u8 = u8::MAX;

/// Version of [`MapRepr`]'s layout.
pub const MAP_FORMAT_VERSION: u8 = 3;

/// Turn of a movement.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Turn {
    /// Right turn.
    Right,
    /// Straight through.
    Straight,
    /// Left turn.
    Left,
}

/// One movement through the junction.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct Path {
    /// Approach lane the movement starts on (movements with the same approach share that lane).
    pub approach: u8,
    /// Exit lane the movement ends on (movements with the same exit merge into it).
    pub exit: u8,
    /// Turn.
    pub turn: Turn,
    /// `s` of the stop line (junction entry), m.
    pub entry_m: f32,
    /// `s` where the path leaves the junction onto its exit lane, m.
    pub exit_m: f32,
    /// Total length, m.
    pub length_m: f32,
}

/// Kind of a conflict point.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConflictKind {
    /// The centre-lines cross inside the junction.
    Crossing,
    /// The two movements merge into the same exit lane.
    Merge,
}

/// A point shared by two movements.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ConflictPoint {
    /// First path (the smaller index).
    pub path_a: u8,
    /// Second path.
    pub path_b: u8,
    /// `s` of the point along `path_a`, m.
    pub s_a_m: f32,
    /// `s` of the point along `path_b`, m.
    pub s_b_m: f32,
    /// Crossing or merge.
    pub kind: ConflictKind,
    /// Acute angle between the two centre-lines at a crossing, radians in (0, π/2]; 0 for a merge. The
    /// shallower the crossing, the longer each vehicle's body overlaps the other's lane (see `shield`).
    pub angle_rad: f32,
    /// For a merge, how far before the point the two centre-lines are already closer than a vehicle width
    /// ([`FOOTPRINT_WIDTH_M`]), the larger of the two paths' distances, m: two bodies there touch although
    /// neither has reached the exit lane. 0 for a crossing (its extent follows from `angle_rad`).
    pub overlap_m: f32,
}

/// Width of the footprint two converging centre-lines must keep apart, m (twice the graph's half-width).
pub const FOOTPRINT_WIDTH_M: f32 = 2.0;

/// Serialized form of a map, as written by `sim-harness` (postcard).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct MapRepr {
    /// [`MAP_FORMAT_VERSION`].
    pub version: u8,
    /// Speed limit, m/s; also the speed normalisation of node features and of the efficiency reward.
    pub speed_limit_mps: f32,
    /// Movements, indexed by path id.
    pub paths: Vec<Path, MAX_PATHS>,
    /// Conflict points.
    pub conflicts: Vec<ConflictPoint, MAX_CONFLICTS>,
}

/// Why a map was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MapError {
    /// Unsupported [`MapRepr::version`].
    Version(u8),
    /// The bytes are not a postcard `MapRepr`.
    Malformed,
    /// Speed limit not finite and positive.
    SpeedLimit,
    /// A path's positions are not finite or not ordered `0 ≤ entry ≤ exit ≤ length`.
    PathGeometry(u8),
    /// A conflict names a path that does not exist, a path with itself, a position off the path, or an
    /// angle outside [0, π/2].
    Conflict(u8),
    /// Two conflicts for the same pair of paths.
    DuplicateConflict(u8),
    /// Too many paths, points or conflicts for the fixed capacities.
    Capacity,
    /// A centre-line has fewer than two points or non-finite coordinates.
    Polyline(u8),
}

impl core::fmt::Display for MapError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            MapError::Version(v) => write!(f, "unsupported map format version {v} (expected {MAP_FORMAT_VERSION})"),
            MapError::Malformed => write!(f, "map bytes are not a postcard MapRepr"),
            MapError::SpeedLimit => write!(f, "speed limit must be finite and positive"),
            MapError::PathGeometry(p) => write!(f, "path {p}: positions must satisfy 0 <= entry <= exit <= length"),
            MapError::Conflict(i) => {
                write!(f, "conflict {i}: unknown path, self-conflict, position off the path or angle outside [0, pi/2]")
            }
            MapError::DuplicateConflict(i) => write!(f, "conflict {i}: a second conflict for the same path pair"),
            MapError::Capacity => write!(f, "map exceeds fixed capacity"),
            MapError::Polyline(p) => write!(f, "path {p}: centre-line needs two or more finite points"),
        }
    }
}

impl core::error::Error for MapError {}

/// A validated intersection map with an O(1) conflict lookup.
#[derive(Clone, Debug)]
pub struct IntersectionMap {
    repr: MapRepr,
    pair: [[u8; MAX_PATHS]; MAX_PATHS],
}

impl IntersectionMap {
    /// Validates a wire map.
    pub fn new(repr: MapRepr) -> Result<Self, MapError> {
        if repr.version != MAP_FORMAT_VERSION {
            return Err(MapError::Version(repr.version));
        }
        if !(repr.speed_limit_mps.is_finite() && repr.speed_limit_mps > 0.0) {
            return Err(MapError::SpeedLimit);
        }
        for (i, p) in repr.paths.iter().enumerate() {
            let ordered = p.entry_m.is_finite()
                && p.exit_m.is_finite()
                && p.length_m.is_finite()
                && 0.0 <= p.entry_m
                && p.entry_m <= p.exit_m
                && p.exit_m <= p.length_m;
            if !ordered {
                return Err(MapError::PathGeometry(i as u8));
            }
        }
        let n = repr.paths.len();
        let mut pair = [[NO_CONFLICT; MAX_PATHS]; MAX_PATHS];
        for (i, c) in repr.conflicts.iter().enumerate() {
            let (a, b) = (c.path_a as usize, c.path_b as usize);
            let on_path = |p: usize, s: f32| s.is_finite() && s >= 0.0 && s <= repr.paths[p].length_m;
            let angle_ok =
                c.angle_rad.is_finite() && (0.0..=core::f32::consts::FRAC_PI_2 + 1e-5).contains(&c.angle_rad);
            let overlap_ok =
                c.overlap_m.is_finite() && c.overlap_m >= 0.0 && (a >= n || c.overlap_m <= repr.paths[a].length_m);
            if !overlap_ok || a >= n || b >= n || a == b || !on_path(a, c.s_a_m) || !on_path(b, c.s_b_m) || !angle_ok {
                return Err(MapError::Conflict(i as u8));
            }
            if pair[a][b] != NO_CONFLICT {
                return Err(MapError::DuplicateConflict(i as u8));
            }
            pair[a][b] = i as u8;
            pair[b][a] = i as u8;
        }
        Ok(Self { repr, pair })
    }

    /// Decodes and validates a postcard map.
    pub fn from_postcard(bytes: &[u8]) -> Result<Self, MapError> {
        let repr: MapRepr = postcard::from_bytes(bytes).map_err(|_| MapError::Malformed)?;
        Self::new(repr)
    }

    /// Encodes the map as postcard into `buf`.
    pub fn to_postcard<'a>(&self, buf: &'a mut [u8]) -> Result<&'a mut [u8], MapError> {
        postcard::to_slice(&self.repr, buf).map_err(|_| MapError::Capacity)
    }

    /// The wire form.
    pub fn repr(&self) -> &MapRepr {
        &self.repr
    }

    /// Speed limit, m/s.
    pub fn speed_limit_mps(&self) -> f32 {
        self.repr.speed_limit_mps
    }

    /// The movement with this id, if any.
    pub fn path(&self, id: u8) -> Option<&Path> {
        self.repr.paths.get(id as usize)
    }

    /// Number of movements.
    pub fn path_count(&self) -> usize {
        self.repr.paths.len()
    }

    /// All conflict points.
    pub fn conflicts(&self) -> &[ConflictPoint] {
        &self.repr.conflicts
    }

    /// The conflict point of two paths as `(s on a, s on b)`, if they have one.
    pub fn conflict(&self, a: u8, b: u8) -> Option<(f32, f32)> {
        let c = self.conflict_point(a, b)?;
        if c.path_a == a { Some((c.s_a_m, c.s_b_m)) } else { Some((c.s_b_m, c.s_a_m)) }
    }

    /// The conflict point record of two paths (in either order), if they have one.
    pub fn conflict_point(&self, a: u8, b: u8) -> Option<&ConflictPoint> {
        let (ai, bi) = (a as usize, b as usize);
        if ai >= MAX_PATHS || bi >= MAX_PATHS {
            return None;
        }
        self.repr.conflicts.get(self.pair[ai][bi] as usize)
    }

    /// The map of the paper's scenario as `sim-harness` builds it in SUMO: a 4-way one-lane junction,
    /// 100 m approaches, 50 m exits, 13.89 m/s, right-hand traffic, 3.2 m lanes, junction half-size 7.2 m.
    ///
    /// Path id = 3·approach + turn, approaches 0 = south, 1 = east, 2 = north, 3 = west (where the vehicle
    /// comes from), turns 0 = right, 1 = straight, 2 = left. Exit lanes are numbered by arm the same way.
    pub fn paper() -> Self {
        PAPER.build(13.89).unwrap_or_else(|_| unreachable_map())
    }

    /// The reference code's geometry (50 m arms, 30 m/s, centre node radius 7.44 m as in the reference code,
    /// which SUMO turns into a junction half-size of 3.2 m + 7.44 m = 10.64 m).
    pub fn reference() -> Self {
        REFERENCE.build(30.0).unwrap_or_else(|_| unreachable_map())
    }
}

/// The built-in geometries are fixed and tested; this only exists so that no code path can panic.
fn unreachable_map() -> IntersectionMap {
    IntersectionMap {
        repr: MapRepr { version: MAP_FORMAT_VERSION, speed_limit_mps: 1.0, paths: Vec::new(), conflicts: Vec::new() },
        pair: [[NO_CONFLICT; MAX_PATHS]; MAX_PATHS],
    }
}

/// A movement's centre-line with its junction entry and exit positions.
#[derive(Clone, Debug)]
pub struct PathGeometry {
    /// Path description (positions are recomputed from the points, see [`MapBuilder::add_path`]).
    pub approach: u8,
    /// Exit lane.
    pub exit: u8,
    /// Turn.
    pub turn: Turn,
    /// Centre-line points in the intersection frame, m.
    pub points: Vec<[f32; 2], MAX_POLYLINE_POINTS>,
    /// Index of the point at the stop line.
    pub entry_point: usize,
    /// Index of the point where the path leaves the junction.
    pub exit_point: usize,
}

impl PathGeometry {
    /// Front-bumper position and heading (radians from +x) at `s` along the centre-line, clamped to its ends.
    pub fn pose_at(&self, s_m: f32) -> ([f32; 2], f32) {
        let mut remaining = s_m.max(0.0);
        let last = self.points.len().saturating_sub(1);
        for k in 0..last {
            let (p, q) = (self.points[k], self.points[k + 1]);
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            let len = libm::hypotf(dx, dy);
            if remaining <= len || k + 1 == last {
                let t = if len > 0.0 { (remaining / len).min(1.0) } else { 0.0 };
                return ([p[0] + t * dx, p[1] + t * dy], libm::atan2f(dy, dx));
            }
            remaining -= len;
        }
        (self.points.first().copied().unwrap_or([0.0, 0.0]), 0.0)
    }
}

/// Centre-lines of the paper scenario's 12 movements (path id order), as [`IntersectionMap::paper`] uses them.
pub fn paper_paths() -> Vec<PathGeometry, MAX_PATHS> {
    PAPER.paths().unwrap_or_default()
}

const PAPER: SquareJunction = SquareJunction { half_size_m: 7.2, lane_offset_m: 1.6, approach_m: 100.0, exit_m: 50.0 };
/// SUMO 1.28 puts the border of a one-lane 4-way junction one lane width plus the corner radius from its
/// centre: 3.2 + 4 = 7.2 m with the default radius (paper), 3.2 + 7.44 = 10.64 m with the reference code's
/// radius 7.44 m; lanes run 1.6 m right of the arm axis (`sim-harness/scenarios`, `sim-harness map`).
const REFERENCE: SquareJunction =
    SquareJunction { half_size_m: 10.64, lane_offset_m: 1.6, approach_m: 50.0, exit_m: 50.0 };

/// Builds a map from centre-lines: path lengths from the polylines, crossing points from segment
/// intersections inside the junction, merge points where two movements from different approaches join one
/// exit lane. `sim-harness` feeds it SUMO's lane shapes; [`IntersectionMap::paper`] feeds it analytic arcs.
#[derive(Default)]
pub struct MapBuilder {
    paths: Vec<PathGeometry, MAX_PATHS>,
}

impl MapBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a movement; its id is the order of addition.
    pub fn add_path(&mut self, path: PathGeometry) -> Result<u8, MapError> {
        let id = self.paths.len() as u8;
        let finite = path.points.iter().all(|p| p[0].is_finite() && p[1].is_finite());
        if path.points.len() < 2
            || !finite
            || path.entry_point > path.exit_point
            || path.exit_point >= path.points.len()
        {
            return Err(MapError::Polyline(id));
        }
        self.paths.push(path).map_err(|_| MapError::Capacity)?;
        Ok(id)
    }

    /// Computes positions and conflicts and validates the result.
    pub fn build(self, speed_limit_mps: f32) -> Result<IntersectionMap, MapError> {
        let mut paths: Vec<Path, MAX_PATHS> = Vec::new();
        for g in &self.paths {
            let at = |k: usize| polyline_length(&g.points[..=k]);
            let path = Path {
                approach: g.approach,
                exit: g.exit,
                turn: g.turn,
                entry_m: at(g.entry_point),
                exit_m: at(g.exit_point),
                length_m: at(g.points.len() - 1),
            };
            paths.push(path).map_err(|_| MapError::Capacity)?;
        }
        let mut conflicts: Vec<ConflictPoint, MAX_CONFLICTS> = Vec::new();
        for a in 0..self.paths.len() {
            for b in a + 1..self.paths.len() {
                let (ga, gb) = (&self.paths[a], &self.paths[b]);
                if ga.approach == gb.approach {
                    continue; // diverging movements share a lane, they do not conflict
                }
                let point = if ga.exit == gb.exit {
                    let overlap = merge_overlap(ga, paths[a].exit_m, gb).max(merge_overlap(gb, paths[b].exit_m, ga));
                    Some((paths[a].exit_m, paths[b].exit_m, ConflictKind::Merge, 0.0, overlap))
                } else {
                    first_crossing(ga, gb).map(|(sa, sb, angle)| (sa, sb, ConflictKind::Crossing, angle, 0.0))
                };
                if let Some((s_a_m, s_b_m, kind, angle_rad, overlap_m)) = point {
                    let c =
                        ConflictPoint { path_a: a as u8, path_b: b as u8, s_a_m, s_b_m, kind, angle_rad, overlap_m };
                    conflicts.push(c).map_err(|_| MapError::Capacity)?;
                }
            }
        }
        IntersectionMap::new(MapRepr { version: MAP_FORMAT_VERSION, speed_limit_mps, paths, conflicts })
    }
}

/// How far before `merge_s_m` the centre-line of `path` comes within [`FOOTPRINT_WIDTH_M`] of `other`'s
/// junction part, m (walked back in 0.1 m steps to the stop line).
fn merge_overlap(path: &PathGeometry, merge_s_m: f32, other: &PathGeometry) -> f32 {
    const STEP_M: f32 = 0.1;
    let entry = polyline_length(&path.points[..=path.entry_point]);
    let junction = &other.points[other.entry_point..=other.exit_point];
    let mut back = 0.0;
    while merge_s_m - back - STEP_M >= entry {
        let (p, _) = path.pose_at(merge_s_m - back - STEP_M);
        let near = junction.windows(2).any(|w| point_segment_distance(p, w[0], w[1]) < FOOTPRINT_WIDTH_M);
        if !near {
            break;
        }
        back += STEP_M;
    }
    back
}

/// Distance from `p` to the segment `a`–`b`.
fn point_segment_distance(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    libm::hypotf(p[0] - (a[0] + t * dx), p[1] - (a[1] + t * dy))
}

fn polyline_length(points: &[[f32; 2]]) -> f32 {
    points.windows(2).map(|w| libm::hypotf(w[1][0] - w[0][0], w[1][1] - w[0][1])).sum()
}

/// First intersection of the junction parts of two centre-lines, as positions along each and the acute angle
/// between the two segments there.
fn first_crossing(a: &PathGeometry, b: &PathGeometry) -> Option<(f32, f32, f32)> {
    let mut s_a = polyline_length(&a.points[..=a.entry_point]);
    for i in a.entry_point..a.exit_point {
        let (p0, p1) = (a.points[i], a.points[i + 1]);
        let seg_a = libm::hypotf(p1[0] - p0[0], p1[1] - p0[1]);
        let mut s_b = polyline_length(&b.points[..=b.entry_point]);
        for j in b.entry_point..b.exit_point {
            let (q0, q1) = (b.points[j], b.points[j + 1]);
            let seg_b = libm::hypotf(q1[0] - q0[0], q1[1] - q0[1]);
            if let Some((t, u)) = segment_intersection(p0, p1, q0, q1) {
                let dot = (p1[0] - p0[0]) * (q1[0] - q0[0]) + (p1[1] - p0[1]) * (q1[1] - q0[1]);
                let cos = (dot / (seg_a * seg_b)).abs().min(1.0);
                return Some((s_a + t * seg_a, s_b + u * seg_b, libm::acosf(cos)));
            }
            s_b += seg_b;
        }
        s_a += seg_a;
    }
    None
}

/// Parameters `(t, u)` in [0, 1] of the intersection of segments p0p1 and q0q1; `None` if parallel or apart.
fn segment_intersection(p0: [f32; 2], p1: [f32; 2], q0: [f32; 2], q1: [f32; 2]) -> Option<(f32, f32)> {
    let r = [p1[0] - p0[0], p1[1] - p0[1]];
    let s = [q1[0] - q0[0], q1[1] - q0[1]];
    let denom = r[0] * s[1] - r[1] * s[0];
    if denom.abs() < 1e-9 {
        return None;
    }
    let qp = [q0[0] - p0[0], q0[1] - p0[1]];
    let t = (qp[0] * s[1] - qp[1] * s[0]) / denom;
    let u = (qp[0] * r[1] - qp[1] * r[0]) / denom;
    // A small tolerance excludes touching at shared endpoints (movements that meet only where they merge).
    const EPS: f32 = 1e-4;
    (t > EPS && t < 1.0 - EPS && u > EPS && u < 1.0 - EPS).then_some((t, u))
}

/// Analytic geometry of a symmetric 4-way one-lane junction with right-hand traffic.
struct SquareJunction {
    half_size_m: f32,
    lane_offset_m: f32,
    approach_m: f32,
    exit_m: f32,
}

impl SquareJunction {
    fn paths(&self) -> Result<Vec<PathGeometry, MAX_PATHS>, MapError> {
        let mut paths = Vec::new();
        for approach in 0..4u8 {
            for (t, turn) in [Turn::Right, Turn::Straight, Turn::Left].into_iter().enumerate() {
                let exit = (approach + 1 + t as u8) % 4;
                paths.push(self.path(approach, exit, turn)?).map_err(|_| MapError::Capacity)?;
            }
        }
        Ok(paths)
    }

    fn build(&self, speed_limit_mps: f32) -> Result<IntersectionMap, MapError> {
        let mut builder = MapBuilder::new();
        for path in self.paths()? {
            builder.add_path(path)?;
        }
        builder.build(speed_limit_mps)
    }

    /// The movement in the frame of an approach from the south (heading north, lane at x = +w), then
    /// rotated by 90° per approach index.
    fn path(&self, approach: u8, exit: u8, turn: Turn) -> Result<PathGeometry, MapError> {
        const ARC_SEGMENTS: usize = 16;
        let (j, w) = (self.half_size_m, self.lane_offset_m);
        let mut pts: Vec<[f32; 2], MAX_POLYLINE_POINTS> = Vec::new();
        let mut push = |p: [f32; 2]| pts.push(p).map_err(|_| MapError::Capacity);
        push([w, -j - self.approach_m])?;
        push([w, -j])?;
        let entry_point = 1;
        let (exit_start, exit_end) = match turn {
            Turn::Straight => ([w, j], [w, j + self.exit_m]),
            Turn::Right => ([j, -w], [j + self.exit_m, -w]),
            Turn::Left => ([-j, w], [-j - self.exit_m, w]),
        };
        match turn {
            Turn::Straight => {}
            Turn::Right | Turn::Left => {
                // Quarter circle from the stop line to the exit lane's start.
                let (centre, radius, sign) =
                    if turn == Turn::Right { ([j, -j], j - w, 1.0) } else { ([-j, -j], j + w, -1.0) };
                for k in 1..ARC_SEGMENTS {
                    let theta = (k as f32 / ARC_SEGMENTS as f32) * core::f32::consts::FRAC_PI_2;
                    // Right: start angle π (point left of centre), sweeping clockwise up to π/2.
                    // Left: start angle 0 (point right of centre), sweeping counter-clockwise up to π/2.
                    let angle = if sign > 0.0 { core::f32::consts::PI - theta } else { theta };
                    push([centre[0] + radius * libm::cosf(angle), centre[1] + radius * libm::sinf(angle)])?;
                }
            }
        }
        push(exit_start)?;
        push(exit_end)?;
        let exit_point = pts.len() - 2;
        let quarter_turns = approach as usize % 4;
        for p in pts.iter_mut() {
            for _ in 0..quarter_turns {
                *p = [-p[1], p[0]]; // rotate 90° counter-clockwise
            }
        }
        Ok(PathGeometry { approach, exit, turn, points: pts, entry_point, exit_point })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossing_angles_follow_the_geometry() {
        let map = IntersectionMap::paper();
        for c in map.conflicts() {
            match c.kind {
                ConflictKind::Merge => assert_eq!(c.angle_rad, 0.0),
                ConflictKind::Crossing => {
                    assert!(c.angle_rad > 0.0 && c.angle_rad <= core::f32::consts::FRAC_PI_2 + 1e-5)
                }
            }
        }
        // Two straight movements from adjacent arms cross at a right angle; straight × left is shallower.
        let degrees = |a: u8, b: u8| map.conflict_point(a, b).unwrap().angle_rad.to_degrees();
        assert!((degrees(1, 4) - 90.0).abs() < 0.01);
        assert!(degrees(1, 5) < 60.0);
        assert_eq!(map.conflict_point(4, 1), map.conflict_point(1, 4));
    }

    #[test]
    fn a_conflict_angle_out_of_range_is_refused() {
        let mut repr = IntersectionMap::paper().repr().clone();
        repr.conflicts[0].angle_rad = 2.0;
        assert_eq!(IntersectionMap::new(repr.clone()).unwrap_err(), MapError::Conflict(0));
        repr.conflicts[0].angle_rad = f32::NAN;
        assert_eq!(IntersectionMap::new(repr).unwrap_err(), MapError::Conflict(0));
    }

    #[test]
    fn paper_map_has_twelve_paths_and_the_known_conflicts() {
        let map = IntersectionMap::paper();
        assert_eq!(map.path_count(), 12);
        // Each right turn conflicts with 2 movements (the merges into its exit), each straight and left
        // with 6; opposite left turns do not cross: 4·2 + 8·6 = 56 ordered = 28 unordered pairs.
        assert_eq!(map.conflicts().len(), 28);
        for p in 0..12u8 {
            let count = (0..12u8).filter(|&q| map.conflict(p, q).is_some()).count();
            let expected = if p % 3 == 0 { 2 } else { 6 };
            assert_eq!(count, expected, "path {p}");
        }
        // Opposite left turns (south→west and north→east) do not conflict.
        assert!(map.conflict(2, 8).is_none());
    }

    #[test]
    fn straight_path_positions_are_exact() {
        let map = IntersectionMap::paper();
        let straight = map.path(1).unwrap();
        assert!((straight.entry_m - 100.0).abs() < 1e-4);
        assert!((straight.exit_m - 114.4).abs() < 1e-4);
        assert!((straight.length_m - 164.4).abs() < 1e-4);
        // South→north straight (x = 1.6) crosses east→west straight (y = 1.6) at (1.6, 1.6):
        // 100 + 7.2 + 1.6 along the first, 100 + 7.2 − 1.6 along the second (it enters at x = 7.2).
        let (s_a, s_b) = map.conflict(1, 4).unwrap();
        assert!((s_a - 108.8).abs() < 1e-3, "{s_a}");
        assert!((s_b - 105.6).abs() < 1e-3, "{s_b}");
        assert_eq!(map.conflict(4, 1), Some((s_b, s_a)));
    }

    /// Converging centre-lines are closer than a car width well before the exit lane: 3–8 m on the paper
    /// map, the longest for a left turn joining a straight movement (the left turn comes in at a shallow angle).
    #[test]
    fn merges_record_how_far_before_the_exit_the_bodies_touch() {
        let map = IntersectionMap::paper();
        let merges: heapless::Vec<&ConflictPoint, MAX_CONFLICTS> =
            map.conflicts().iter().filter(|c| c.kind == ConflictKind::Merge).collect();
        assert_eq!(merges.len(), 12);
        for c in &merges {
            assert!((3.0..8.0).contains(&c.overlap_m), "{c:?}");
        }
        for c in map.conflicts().iter().filter(|c| c.kind == ConflictKind::Crossing) {
            assert_eq!(c.overlap_m, 0.0);
        }
        let turn = |c: &ConflictPoint| (map.path(c.path_a).unwrap().turn, map.path(c.path_b).unwrap().turn);
        let overlap_of = |turns: (Turn, Turn)| {
            merges.iter().find(|c| turn(c) == turns || turn(c) == (turns.1, turns.0)).unwrap().overlap_m
        };
        assert!(overlap_of((Turn::Left, Turn::Straight)) > overlap_of((Turn::Right, Turn::Straight)));
        let mut repr = map.repr().clone();
        let k = repr.conflicts.iter().position(|c| c.kind == ConflictKind::Merge).unwrap();
        repr.conflicts[k].overlap_m = -1.0;
        assert_eq!(IntersectionMap::new(repr.clone()).unwrap_err(), MapError::Conflict(k as u8));
        repr.conflicts[k].overlap_m = f32::NAN;
        assert_eq!(IntersectionMap::new(repr).unwrap_err(), MapError::Conflict(k as u8));
    }

    #[test]
    fn merges_sit_at_the_exit_start() {
        let map = IntersectionMap::paper();
        // South→east right turn (0) and north→east left turn (8) both exit east (arm 1).
        assert_eq!(map.path(0).unwrap().exit, map.path(8).unwrap().exit);
        let (s_a, s_b) = map.conflict(0, 8).unwrap();
        assert_eq!(s_a, map.path(0).unwrap().exit_m);
        assert_eq!(s_b, map.path(8).unwrap().exit_m);
        let merge = map.conflicts().iter().find(|c| c.path_a == 0 && c.path_b == 8).unwrap();
        assert_eq!(merge.kind, ConflictKind::Merge);
    }

    #[test]
    fn map_round_trips_through_postcard() {
        let map = IntersectionMap::paper();
        let mut buf = [0u8; 4096];
        let bytes = map.to_postcard(&mut buf).unwrap();
        let back = IntersectionMap::from_postcard(bytes).unwrap();
        assert_eq!(back.repr(), map.repr());
        assert_eq!(IntersectionMap::from_postcard(&bytes[..bytes.len() / 2]).err(), Some(MapError::Malformed));
    }

    #[test]
    fn invalid_maps_are_rejected_with_a_reason() {
        let mut repr = IntersectionMap::paper().repr().clone();
        repr.version = 7;
        assert_eq!(IntersectionMap::new(repr.clone()).err(), Some(MapError::Version(7)));
        repr.version = MAP_FORMAT_VERSION;
        repr.paths[3].exit_m = f32::NAN;
        assert_eq!(IntersectionMap::new(repr.clone()).err(), Some(MapError::PathGeometry(3)));
        let mut repr = IntersectionMap::paper().repr().clone();
        repr.conflicts[0].path_b = 40;
        assert_eq!(IntersectionMap::new(repr).err(), Some(MapError::Conflict(0)));
        let mut repr = IntersectionMap::paper().repr().clone();
        let dup = repr.conflicts[0];
        repr.conflicts.push(dup).unwrap();
        assert!(matches!(IntersectionMap::new(repr).err(), Some(MapError::DuplicateConflict(_))));
    }

    #[test]
    fn poses_follow_the_centre_lines() {
        let paths = paper_paths();
        // South→north straight, 10 m before the stop line: (1.6, −17.2) heading north.
        let (p, h) = paths[1].pose_at(90.0);
        assert!((p[0] - 1.6).abs() < 1e-4 && (p[1] + 17.2).abs() < 1e-4);
        assert!((h - core::f32::consts::FRAC_PI_2).abs() < 1e-5);
        // East approach heads west.
        let (p, h) = paths[4].pose_at(80.0);
        assert!((p[0] - 27.2).abs() < 1e-4 && (p[1] - 1.6).abs() < 1e-4);
        assert!((h.abs() - core::f32::consts::PI).abs() < 1e-5);
        // A right turn ends heading east.
        let (_, h) = paths[0].pose_at(paths[0].points.len() as f32 * 100.0);
        assert!(h.abs() < 1e-5);
    }

    #[test]
    fn reference_map_uses_its_speed_limit() {
        let map = IntersectionMap::reference();
        assert_eq!(map.speed_limit_mps(), 30.0);
        assert!((map.path(1).unwrap().entry_m - 50.0).abs() < 1e-4);
    }
}
