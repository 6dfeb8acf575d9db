//! Inference: the [`Policy`] trait, and the native fixed-size actor (Fig. 2 of the paper) in f32 with
//! nalgebra, without heap.
//!
//! The native actor computes exactly the network of `onnx/README.md`, but walks the sparse edge list
//! instead of the dense `[R, N, N]` adjacency: edges arrive grouped by (target, relation), so each
//! neighbourhood is averaged once and multiplied once, and empty relations and padding slots cost nothing.
//! Scratch is two `N × 64` buffers inside the actor (16 KiB at `N = 32`); the weights are borrowed.

use nalgebra::{Const, MatrixView, SVector};

use crate::graph::{Edge, Graph};
use crate::weights::{CONV1_IN, EDGE_HIDDEN, HIDDEN, NODE_IN, PARAM_COUNT, RELATIONS, WeightsView, offset};

/// Something that maps a graph to one acceleration per node slot.
pub trait Policy<const N: usize, const E: usize> {
    /// Why inference failed (the native actor cannot fail).
    type Error: core::fmt::Debug;

    /// Writes one acceleration (m/s²) per slot of `graph` into `out`; padding slots get 0.
    /// Outputs are not yet clamped or checked: that is the shield's job.
    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error>;

    /// `(a_min, a_max)` of the policy's output, m/s².
    fn bounds(&self) -> (f32, f32);
}

type Vector<const D: usize> = SVector<f32, D>;
type View<'a, const R: usize, const C: usize> = MatrixView<'a, f32, Const<R>, Const<C>>;

/// The actor, running on borrowed weights.
pub struct NativeActor<'w, const N: usize> {
    weights: WeightsView<'w>,
    encoded: [[f32; HIDDEN]; N],
    hidden: [[f32; HIDDEN]; N],
}

impl<'w, const N: usize> NativeActor<'w, N> {
    /// An actor over `weights`.
    pub fn new(weights: WeightsView<'w>) -> Self {
        Self { weights, encoded: [[0.0; HIDDEN]; N], hidden: [[0.0; HIDDEN]; N] }
    }

    fn params(&self) -> &'w [f32; PARAM_COUNT] {
        self.weights.params()
    }

    fn matrix<const R: usize, const C: usize>(&self, at: usize) -> View<'w, R, C> {
        // In range by construction: every offset comes from the layout table, whose end is PARAM_COUNT.
        View::<R, C>::from_slice(&self.params()[at..at + R * C])
    }

    fn vector<const D: usize>(&self, at: usize) -> Vector<D> {
        Vector::<D>::from_column_slice(&self.params()[at..at + D])
    }

    /// `ReLU(W_e g + b_e)` of one edge.
    fn encode_edge(&self, features: [f32; 2]) -> Vector<EDGE_HIDDEN> {
        let mut e = self.vector::<EDGE_HIDDEN>(offset::EDGE_B);
        e.gemv(1.0, &self.matrix::<EDGE_HIDDEN, 2>(offset::EDGE_W), &Vector::<2>::from(features), 1.0);
        relu(&mut e);
        e
    }
}

fn relu<const D: usize>(v: &mut Vector<D>) {
    v.apply(|x| *x = x.max(0.0));
}

/// Calls `visit(relation, edges)` for each run of `edges` with one relation (edges of one target, sorted).
fn for_each_relation(edges: &[Edge], mut visit: impl FnMut(usize, &[Edge])) {
    let mut start = 0;
    while start < edges.len() {
        let relation = edges[start].relation;
        let mut end = start + 1;
        while end < edges.len() && edges[end].relation == relation {
            end += 1;
        }
        visit(relation.0 as usize, &edges[start..end]);
        start = end;
    }
}

/// The incoming edges of `target`: a contiguous run of the (target, relation, source)-sorted edge list.
fn incoming(edges: &[Edge], target: usize) -> &[Edge] {
    let start = edges.partition_point(|e| (e.target as usize) < target);
    let end = edges.partition_point(|e| (e.target as usize) <= target);
    &edges[start..end]
}

impl<const N: usize, const E: usize> Policy<N, E> for NativeActor<'_, N> {
    type Error = core::convert::Infallible;

    fn bounds(&self) -> (f32, f32) {
        (self.weights.a_min, self.weights.a_max)
    }

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        let nodes = graph.nodes();
        self.run(nodes.len(), |slot| nodes[slot].features, graph.edges(), graph.omega(), out);
        Ok(())
    }
}

/// Why [`NativeActor::infer_parts`] refused its inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PartsError {
    /// More feature rows than slots.
    TooManyNodes,
    /// An edge whose endpoint is not a node, a self-loop, or a relation out of range.
    BadEdge,
    /// Edges not sorted by (target, relation, source), or one ordered pair twice.
    Unsorted,
}

impl<const N: usize> NativeActor<'_, N> {
    /// The same inference on a graph given as parts (the compact graph of `sim-harness/PROTOCOL.md`): node
    /// features per slot, edges sorted by (target, relation, source), ω. Checks the parts first (O(edges)), so
    /// recorded graphs can be replayed without the graph builder.
    pub fn infer_parts(
        &mut self,
        features: &[[f32; NODE_IN]],
        edges: &[Edge],
        omega: f32,
        out: &mut [f32; N],
    ) -> Result<(), PartsError> {
        let n = features.len();
        if n > N {
            return Err(PartsError::TooManyNodes);
        }
        let key = |e: &Edge| (e.target, e.relation.0, e.source);
        for e in edges {
            if e.source as usize >= n
                || e.target as usize >= n
                || e.source == e.target
                || e.relation.0 as usize >= RELATIONS
            {
                return Err(PartsError::BadEdge);
            }
        }
        if edges.windows(2).any(|w| key(&w[0]) >= key(&w[1])) {
            return Err(PartsError::Unsorted);
        }
        self.run(n, |slot| features[slot], edges, omega, out);
        Ok(())
    }

    /// The network on `n` nodes whose features `feature(slot)` gives, over `edges` (sorted, endpoints below `n`).
    fn run(
        &mut self,
        n: usize,
        feature: impl Fn(usize) -> [f32; NODE_IN],
        edges: &[Edge],
        omega: f32,
        out: &mut [f32; N],
    ) {
        *out = [0.0; N];
        let n = n.min(N);

        // Encoders.
        let node_w = self.matrix::<HIDDEN, NODE_IN>(offset::NODE_W);
        for slot in 0..n {
            let mut h = self.vector::<HIDDEN>(offset::NODE_B);
            h.gemv(1.0, &node_w, &Vector::<NODE_IN>::from(feature(slot)), 1.0);
            relu(&mut h);
            self.encoded[slot].copy_from_slice(h.as_slice());
        }
        let mut o = self.vector::<HIDDEN>(offset::OMEGA_B);
        o.gemv(1.0, &self.matrix::<HIDDEN, 2>(offset::OMEGA_W), &Vector::<2>::new(omega, 1.0 - omega), 1.0);
        relu(&mut o);
        // The ω half of the head is the same for every vehicle: compute it once.
        let head_w = self.params();
        let head_h = View::<HIDDEN, HIDDEN>::from_slice(&head_w[offset::HEAD_W..offset::HEAD_W + HIDDEN * HIDDEN]);
        let head_o = View::<HIDDEN, HIDDEN>::from_slice(
            &head_w[offset::HEAD_W + HIDDEN * HIDDEN..offset::HEAD_W + 2 * HIDDEN * HIDDEN],
        );
        let mut head_bias = self.vector::<HIDDEN>(offset::HEAD_B);
        head_bias.gemv(1.0, &head_o, &o, 1.0);

        // RGCN⁺: h1_i = ReLU(W_0 n_i + Σ_r W1_r [mean_r n_j ‖ mean_r ẽ_ji] + b_1).
        let self_w = self.matrix::<HIDDEN, HIDDEN>(offset::CONV1_SELF);
        for target in 0..n {
            let mut acc = self.vector::<HIDDEN>(offset::CONV1_B);
            acc.gemv(1.0, &self_w, &Vector::<HIDDEN>::from_column_slice(&self.encoded[target]), 1.0);
            for_each_relation(incoming(edges, target), |r, run| {
                let mut message = Vector::<CONV1_IN>::zeros();
                for e in run {
                    let n = &self.encoded[e.source as usize];
                    for (m, x) in message.iter_mut().zip(n.iter()) {
                        *m += x;
                    }
                    let ee = self.encode_edge(e.features);
                    for (m, x) in message.iter_mut().skip(HIDDEN).zip(ee.iter()) {
                        *m += x;
                    }
                }
                let w = self.matrix::<HIDDEN, CONV1_IN>(offset::CONV1_REL + r * HIDDEN * CONV1_IN);
                acc.gemv(1.0 / run.len() as f32, &w, &message, 1.0);
            });
            relu(&mut acc);
            self.hidden[target].copy_from_slice(acc.as_slice());
        }

        // RGCN, FF and decoder per vehicle: h2_i = ReLU(W_root h1_i + Σ_r W2_r mean_r h1_j + b_2).
        let root_w = self.matrix::<HIDDEN, HIDDEN>(offset::CONV2_ROOT);
        let decoder = self.vector::<HIDDEN>(offset::DEC_W);
        let decoder_bias = self.params()[offset::DEC_B];
        let (a_min, a_max) = (self.weights.a_min, self.weights.a_max);
        let (mid, half) = ((a_max + a_min) * 0.5, (a_max - a_min) * 0.5);
        for (target, slot_out) in out.iter_mut().enumerate().take(n) {
            let mut acc = self.vector::<HIDDEN>(offset::CONV2_B);
            acc.gemv(1.0, &root_w, &Vector::<HIDDEN>::from_column_slice(&self.hidden[target]), 1.0);
            for_each_relation(incoming(edges, target), |r, run| {
                let mut message = Vector::<HIDDEN>::zeros();
                for e in run {
                    for (m, x) in message.iter_mut().zip(self.hidden[e.source as usize].iter()) {
                        *m += x;
                    }
                }
                let w = self.matrix::<HIDDEN, HIDDEN>(offset::CONV2_REL + r * HIDDEN * HIDDEN);
                acc.gemv(1.0 / run.len() as f32, &w, &message, 1.0);
            });
            relu(&mut acc);
            let mut z = head_bias;
            z.gemv(1.0, &head_h, &acc, 1.0);
            relu(&mut z);
            let y = decoder.dot(&z) + decoder_bias;
            *slot_out = mid + half * libm::tanhf(y);
        }
    }
}

const _: () = assert!(RELATIONS == crate::graph::RELATIONS);

/// The weights compiled into this binary from `onnx/pareto.weights` (decoded at compile time into flash).
#[cfg(feature = "embedded-model")]
pub static EMBEDDED_WEIGHTS: crate::weights::ActorWeights<[f32; PARAM_COUNT]> =
    match crate::weights::ActorWeights::from_blob(include_bytes!("../../onnx/pareto.weights")) {
        Ok(w) => w,
        Err(_) => panic!("onnx/pareto.weights is not a valid weight blob: run `cargo run -p sim-harness -- weights`"),
    };

#[cfg(all(test, feature = "std"))]
mod tests {
    extern crate std;
    use super::*;
    use crate::graph::Vehicle;
    use crate::map::IntersectionMap;
    use crate::message::Powertrain;
    use crate::weights::ActorWeights;
    use std::vec::Vec;

    fn weights() -> ActorWeights<std::boxed::Box<[f32; PARAM_COUNT]>> {
        // Deterministic pseudo-random weights in ±0.15.
        let mut state = 0x2545_f491u32;
        let params: Vec<f32> = (0..PARAM_COUNT)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (state as f32 / u32::MAX as f32 - 0.5) * 0.3
            })
            .collect();
        ActorWeights::from_params(-5.0, 5.0, params).unwrap()
    }

    fn vehicle(id: u32, path: u8, s_m: f32, xy: [f32; 2], h: f32, p: Powertrain) -> Vehicle {
        Vehicle { id, path, s_m, xy_m: xy, heading_rad: h, speed_mps: 8.0, accel_mps2: 0.5, powertrain: p }
    }

    #[test]
    fn outputs_stay_in_bounds_and_padding_is_zero() {
        let w = weights();
        let map = IntersectionMap::paper();
        let mut g: Graph<8, 56> = Graph::new();
        let vs = [
            vehicle(1, 1, 90.0, [1.6, -17.2], core::f32::consts::FRAC_PI_2, Powertrain::Petrol),
            vehicle(2, 4, 80.0, [27.2, 1.6], core::f32::consts::PI, Powertrain::Electric),
            vehicle(3, 1, 70.0, [1.6, -37.2], core::f32::consts::FRAC_PI_2, Powertrain::Electric),
        ];
        g.build(&map, &vs, 0.2).unwrap();
        let mut actor = NativeActor::<8>::new(w.view());
        let mut out = [f32::NAN; 8];
        actor.infer(&g, &mut out).unwrap();
        assert!(out[..3].iter().all(|a| (-5.0..=5.0).contains(a)));
        assert_eq!(&out[3..], &[0.0; 5]);
    }

    #[test]
    fn vehicle_without_neighbours_ignores_far_away_traffic() {
        // A vehicle with no edges depends only on its own features and ω.
        let w = weights();
        let map = IntersectionMap::paper();
        let alone = vehicle(1, 1, 150.0, [1.6, 40.0], core::f32::consts::FRAC_PI_2, Powertrain::Petrol);
        let other = vehicle(2, 4, 80.0, [27.2, 1.6], core::f32::consts::PI, Powertrain::Electric);
        let mut g: Graph<4, 12> = Graph::new();
        let mut actor = NativeActor::<4>::new(w.view());
        let (mut a, mut b) = ([0.0; 4], [0.0; 4]);
        g.build(&map, &[alone], 0.6).unwrap();
        actor.infer(&g, &mut a).unwrap();
        g.build(&map, &[alone, other], 0.6).unwrap();
        assert!(g.edges().is_empty());
        actor.infer(&g, &mut b).unwrap();
        assert_eq!(a[0], b[0]);
    }

    #[test]
    fn omega_changes_the_output() {
        let w = weights();
        let map = IntersectionMap::paper();
        let mut g: Graph<4, 12> = Graph::new();
        let mut actor = NativeActor::<4>::new(w.view());
        let v = [vehicle(1, 1, 90.0, [1.6, -17.2], core::f32::consts::FRAC_PI_2, Powertrain::Petrol)];
        let (mut a, mut b) = ([0.0; 4], [0.0; 4]);
        g.build(&map, &v, 0.0).unwrap();
        actor.infer(&g, &mut a).unwrap();
        g.build(&map, &v, 1.0).unwrap();
        actor.infer(&g, &mut b).unwrap();
        assert_ne!(a[0], b[0]);
    }
}
