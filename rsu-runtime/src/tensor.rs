//! The dense tensor contract of the exported ONNX model (`onnx/README.md`), produced from a [`Graph`] by one
//! function, [`DenseInputs::fill`].
//!
//! The native model does not need these tensors (it walks the sparse edge list); they feed tract, the golden
//! files and anything outside Rust. At `N = 32` they take 41 KiB, so they live in caller-owned storage.

use crate::graph::{EDGE_FEATURES, Graph, NODE_FEATURES, RELATIONS};

/// Contract version, also in the ONNX metadata as `rsu.contract_version`.
pub const CONTRACT_VERSION: u32 = 1;

/// ONNX input names, in order.
pub const INPUT_NAMES: [&str; 5] = ["node_features", "node_mask", "adjacency", "edge_features", "omega"];
/// ONNX output name.
pub const OUTPUT_NAME: &str = "acceleration";

/// The five dense inputs for `N` slots (batch dimension 1 implied).
#[derive(Clone, Debug, PartialEq)]
pub struct DenseInputs<const N: usize> {
    /// `[N, 4]`
    pub node_features: [[f32; NODE_FEATURES]; N],
    /// `[N]`
    pub node_mask: [f32; N],
    /// `[R, N, N]`, `adjacency[r][i][j] = 1` iff edge j → i of relation r.
    pub adjacency: [[[f32; N]; N]; RELATIONS],
    /// `[N, N, 2]`, features of edge j → i at `[i][j]`.
    pub edge_features: [[[f32; EDGE_FEATURES]; N]; N],
    /// `[1]`
    pub omega: f32,
}

impl<const N: usize> Default for DenseInputs<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> DenseInputs<N> {
    /// All zeros (an empty scene with ω = 0).
    pub const fn new() -> Self {
        Self {
            node_features: [[0.0; NODE_FEATURES]; N],
            node_mask: [0.0; N],
            adjacency: [[[0.0; N]; N]; RELATIONS],
            edge_features: [[[0.0; EDGE_FEATURES]; N]; N],
            omega: 0.0,
        }
    }

    /// Writes `graph` in the contract's layout; padding slots are zero.
    pub fn fill<const E: usize>(&mut self, graph: &Graph<N, E>) {
        *self = Self::new();
        self.omega = graph.omega();
        for (slot, node) in graph.nodes().iter().enumerate() {
            self.node_features[slot] = node.features;
            self.node_mask[slot] = 1.0;
        }
        for e in graph.edges() {
            let (i, j) = (e.target as usize, e.source as usize);
            self.adjacency[e.relation.0 as usize][i][j] = 1.0;
            self.edge_features[i][j] = e.features;
        }
    }

    /// Each input flattened in row-major order, in [`INPUT_NAMES`] order, with its ONNX shape.
    pub fn for_each_input(&self, mut visit: impl FnMut(&str, &[usize], &mut dyn Iterator<Item = f32>)) {
        visit(INPUT_NAMES[0], &[1, N, NODE_FEATURES], &mut self.node_features.iter().flatten().copied());
        visit(INPUT_NAMES[1], &[1, N], &mut self.node_mask.iter().copied());
        visit(INPUT_NAMES[2], &[1, RELATIONS, N, N], &mut self.adjacency.iter().flatten().flatten().copied());
        visit(INPUT_NAMES[3], &[1, N, N, EDGE_FEATURES], &mut self.edge_features.iter().flatten().flatten().copied());
        visit(INPUT_NAMES[4], &[1, 1], &mut core::iter::once(self.omega));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::Vehicle;
    use crate::map::IntersectionMap;
    use crate::message::Powertrain;

    #[test]
    fn fill_places_edges_at_target_row_source_column() {
        let map = IntersectionMap::paper();
        let v = |id, path, s, xy, h| Vehicle {
            id,
            path,
            s_m: s,
            xy_m: xy,
            heading_rad: h,
            speed_mps: 5.0,
            accel_mps2: 1.0,
            powertrain: Powertrain::Petrol,
        };
        let mut g: Graph<4, 12> = Graph::new();
        let leader = v(9, 1, 95.0, [1.6, -12.2], core::f32::consts::FRAC_PI_2);
        let follower = v(2, 1, 80.0, [1.6, -27.2], core::f32::consts::FRAC_PI_2);
        g.build(&map, &[leader, follower], 0.75).unwrap();
        let mut d = DenseInputs::<4>::new();
        d.fill(&g);
        // Slot 0 = id 2 (follower), slot 1 = id 9 (leader); edge 1 → 0 of relation 0 (same lane pp).
        assert_eq!(d.adjacency[0][0][1], 1.0);
        assert_eq!(d.adjacency.iter().flatten().flatten().sum::<f32>(), 1.0);
        assert_eq!(d.edge_features[0][1], g.edges()[0].features);
        assert_eq!(d.node_mask, [1.0, 1.0, 0.0, 0.0]);
        assert_eq!(d.omega, 0.75);
        let mut sizes = [0usize; 5];
        let mut k = 0;
        d.for_each_input(|_, shape, values| {
            assert_eq!(shape.iter().product::<usize>(), values.count());
            sizes[k] = shape.iter().product();
            k += 1;
        });
        assert_eq!(sizes, [16, 4, 128, 32, 1]);
    }
}
