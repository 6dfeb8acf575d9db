//! Inference: the [`Policy`] trait, and the native fixed-size actor (Fig. 2 of the paper) in f32, without heap.
//!
//! The native actor computes exactly the network of `onnx/README.md`, but walks the sparse edge list
//! instead of the dense `[R, N, N]` adjacency: edges arrive grouped by (target, relation), so each
//! neighbourhood is averaged once and multiplied once, and empty relations and padding slots cost nothing.
//!
//! Kernel layout (chosen by `benches/inference.rs`, which times the candidate register blocks and the
//! instruction sets): every product is a small matrix–matrix product of a weight matrix with `BLOCK` = 4
//! inputs at a time — 4 vehicles, or 4 (target, relation) pairs of one relation — accumulating 16 output rows
//! per input in registers, so a weight column is loaded once per 4 inputs. One pair at a time (a mat-vec)
//! would re-read a 16–24 KB weight matrix per pair: 1.7–1.9× slower at N = 32 in the same (x86-64 baseline)
//! instruction set. On x86-64 hosts with AVX2, [`NativeActor`] runs the same code compiled for AVX2 (a further
//! 2.1–2.6×).
//!
//! The actor holds nothing but its borrowed weights: its scratch, two `N × 64` activation buffers (16 KiB at
//! `N = 32`) and one block's inputs and outputs (~3 KB), lives on the stack during a call. Held in the actor,
//! it would count twice on the firmware: in `.bss`, and again on the start-up stack where the actor is built.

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
///
/// # Example
///
/// The embedded policy on two vehicles approaching on crossing paths: one acceleration per vehicle within the
/// policy's bounds, 0 in the padding slots. The native actor cannot fail (`Error = Infallible`). Its outputs
/// then go through the shield, which advises each vehicle a safe acceleration within the same bounds.
///
/// ```
/// # #[cfg(feature = "embedded-model")]
/// # fn main() -> Result<(), rsu_runtime::graph::GraphError> {
/// use rsu_runtime::graph::{Graph, Vehicle};
/// use rsu_runtime::map::{IntersectionMap, paper_paths};
/// use rsu_runtime::message::Powertrain;
/// use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor, Policy};
/// use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
///
/// let map = IntersectionMap::paper();
/// let vehicle = |id, path: u8, s_m| {
///     let (xy_m, heading_rad) = paper_paths()[path as usize].pose_at(s_m);
///     Vehicle { id, path, s_m, xy_m, heading_rad, speed_mps: 10.0, accel_mps2: 0.0, powertrain: Powertrain::Petrol }
/// };
/// let mut graph: Graph<8, 56> = Graph::new();
/// graph.build(&map, &[vehicle(1, 1, 90.0), vehicle(2, 4, 80.0)], 0.5)?;
///
/// let mut actor = NativeActor::<8>::new(EMBEDDED_WEIGHTS.view());
/// let (a_min, a_max) = (EMBEDDED_WEIGHTS.a_min, EMBEDDED_WEIGHTS.a_max);
/// let mut proposed = [f32::NAN; 8];
/// let Ok(()) = actor.infer(&graph, &mut proposed);
/// assert!(proposed[..2].iter().all(|a| (a_min..=a_max).contains(a)));
/// assert_eq!(proposed[2..], [0.0; 6]);
///
/// let mut shield = Shield::<8>::new(ShieldConfig::new(map.speed_limit_mps(), a_min, a_max));
/// let mut verdicts = [Verdict::Advise(0.0); 8];
/// shield.check(&map, &graph, &proposed, &mut verdicts);
/// assert!(verdicts[..2].iter().all(|v| matches!(v, Verdict::Advise(a) if (a_min..=a_max).contains(a))));
/// # Ok(())
/// # }
/// # #[cfg(not(feature = "embedded-model"))]
/// # fn main() {}
/// ```
pub struct NativeActor<'w, const N: usize> {
    weights: WeightsView<'w>,
    /// `N` only fixes the output width; the scratch lives on the stack during a call (see the module docs).
    slots: core::marker::PhantomData<[f32; N]>,
}

impl<'w, const N: usize> NativeActor<'w, N> {
    /// An actor over `weights`.
    pub fn new(weights: WeightsView<'w>) -> Self {
        Self { weights, slots: core::marker::PhantomData }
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
}

fn relu<const D: usize>(v: &mut Vector<D>) {
    v.apply(|x| *x = x.max(0.0));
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
    ///
    /// On x86-64 hosts with AVX2 the same code runs compiled for AVX2 (twice the vector width of the x86-64
    /// baseline, measured 2.1–2.6× faster: README, inference figures); elsewhere as compiled for the target.
    fn run(&self, n: usize, feature: impl Fn(usize) -> [f32; NODE_IN], edges: &[Edge], omega: f32, out: &mut [f32; N]) {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::arch::is_x86_feature_detected!("avx2") {
            #[allow(unsafe_code)]
            // SAFETY: `run_avx2` only requires AVX2, which this CPU has (detected just above).
            unsafe {
                self.run_avx2(n, feature, edges, omega, out)
            };
            return;
        }
        self.run_portable(n, feature, edges, omega, out);
    }

    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2")]
    fn run_avx2(
        &self,
        n: usize,
        feature: impl Fn(usize) -> [f32; NODE_IN],
        edges: &[Edge],
        omega: f32,
        out: &mut [f32; N],
    ) {
        self.run_portable(n, feature, edges, omega, out);
    }

    /// [`Self::run`]'s arithmetic. Every product runs through [`block_product`]: [`BLOCK`] vehicles (or
    /// (target, relation) pairs of one relation) at a time, so each weight matrix is read once per block instead
    /// of once per vehicle or pair. Inlined into its callers, so that `run_avx2` compiles all of it for AVX2.
    #[inline(always)]
    fn run_portable(
        &self,
        n: usize,
        feature: impl Fn(usize) -> [f32; NODE_IN],
        edges: &[Edge],
        omega: f32,
        out: &mut [f32; N],
    ) {
        *out = [0.0; N];
        let n = n.min(N);
        let params = self.params();
        // Per-vehicle activations: n_i, then h1_i here, h2_i in `encoded` once n_i is done with.
        let mut encoded = [[0.0f32; HIDDEN]; N];
        let mut hidden = [[0.0f32; HIDDEN]; N];

        // Encoders.
        let node_w = self.matrix::<HIDDEN, NODE_IN>(offset::NODE_W);
        for (slot, row) in encoded.iter_mut().enumerate().take(n) {
            let mut h = self.vector::<HIDDEN>(offset::NODE_B);
            h.gemv(1.0, &node_w, &Vector::<NODE_IN>::from(feature(slot)), 1.0);
            relu(&mut h);
            row.copy_from_slice(h.as_slice());
        }
        let mut o = self.vector::<HIDDEN>(offset::OMEGA_B);
        o.gemv(1.0, &self.matrix::<HIDDEN, 2>(offset::OMEGA_W), &Vector::<2>::new(omega, 1.0 - omega), 1.0);
        relu(&mut o);
        // The ω half of the head is the same for every vehicle: compute it once.
        let head_o = View::<HIDDEN, HIDDEN>::from_slice(&params[offset::HEAD_W + HIDDEN * HIDDEN..][..HIDDEN * HIDDEN]);
        let mut head_bias = self.vector::<HIDDEN>(offset::HEAD_B);
        head_bias.gemv(1.0, &head_o, &o, 1.0);
        let head_bias: [f32; HIDDEN] = head_bias.into();

        // Where each target's incoming edges start and end (edges are sorted by target, then relation).
        let mut start = [0usize; N];
        let mut end = [0usize; N];
        let mut at = 0;
        for target in 0..n {
            start[target] = at;
            while at < edges.len() && edges[at].target as usize == target {
                at += 1;
            }
            end[target] = at;
        }

        // RGCN⁺: h1_i = ReLU(W_0 n_i + Σ_r W1_r [mean_r n_j ‖ mean_r ẽ_ji] + b_1), accumulated in `hidden`.
        let conv1_b = column(params, offset::CONV1_B);
        node_products(columns(params, offset::CONV1_SELF), &encoded, &mut hidden, n, conv1_b);
        let edge_w = columns(params, offset::EDGE_W);
        let edge_b = column(params, offset::EDGE_B);
        let layer1 = LayerInputs { rows: &encoded, edge_w, edge_b, params };
        let mut cursor = start;
        for_each_pair_block::<N, CONV1_IN>(edges, n, &mut cursor, &end, &layer1, &mut hidden);
        for h in hidden.iter_mut().take(n) {
            h.iter_mut().for_each(|x| *x = x.max(0.0));
        }

        // RGCN: h2_i = ReLU(W_root h1_i + Σ_r W2_r mean_r h1_j + b_2), accumulated in `encoded` (n_i is done).
        let mut cursor = start;
        let conv2_b = column(params, offset::CONV2_B);
        node_products(columns(params, offset::CONV2_ROOT), &hidden, &mut encoded, n, conv2_b);
        let layer2 = LayerInputs { rows: &hidden, edge_w, edge_b, params };
        for_each_pair_block::<N, HIDDEN>(edges, n, &mut cursor, &end, &layer2, &mut encoded);
        for h in encoded.iter_mut().take(n) {
            h.iter_mut().for_each(|x| *x = x.max(0.0));
        }

        // FF head and decoder: a_i = mid + half · tanh(w_d · ReLU(W_h h2_i + W_o o + b_h) + b_d).
        let head_h = columns(params, offset::HEAD_W);
        let decoder: &[f32; HIDDEN] = column(params, offset::DEC_W);
        let decoder_bias = params[offset::DEC_B];
        let (a_min, a_max) = (self.weights.a_min, self.weights.a_max);
        let (mid, half) = ((a_max + a_min) * 0.5, (a_max - a_min) * 0.5);
        // z_i before its ReLU, in `hidden` (h1 is done with).
        node_products(head_h, &encoded, &mut hidden, n, &head_bias);
        for (slot_out, z) in out.iter_mut().zip(&hidden).take(n) {
            let y = z.iter().zip(decoder).map(|(z, w)| z.max(0.0) * w).sum::<f32>() + decoder_bias;
            *slot_out = mid + half * libm::tanhf(y);
        }
    }
}

/// Vehicles (or pairs) one [`block_product`] call handles: each weight column is loaded once per block.
/// Chosen by `benches/inference.rs` (groups `inference_*`), with [`STRIP`].
const BLOCK: usize = 4;
/// Output rows the kernel accumulates at a time per vehicle: [`BLOCK`] × `STRIP` partial sums stay in registers
/// (8 of AVX2's 16, 16 of NEON's 32 vector registers).
const STRIP: usize = 16;
const _: () = assert!(HIDDEN.is_multiple_of(STRIP));

/// `y[j] += W x[j]` for the `B` inputs `x[j]`, `S` output rows at a time; `w` is `W`'s columns (column-major
/// `HIDDEN × K`).
#[inline(always)]
fn product<const K: usize, const B: usize, const S: usize>(
    w: &[[f32; HIDDEN]; K],
    x: &[&[f32; K]; B],
    y: &mut [&mut [f32; HIDDEN]; B],
) {
    for strip in 0..HIDDEN / S {
        let rows = strip * S..(strip + 1) * S;
        let mut acc = [[0.0f32; S]; B];
        for (k, column) in w.iter().enumerate() {
            let column = &column[rows.clone()];
            for (acc, x) in acc.iter_mut().zip(x) {
                let s = x[k];
                for (a, w) in acc.iter_mut().zip(column) {
                    *a += s * w;
                }
            }
        }
        for (y, acc) in y.iter_mut().zip(&acc) {
            add(&mut y[rows.clone()], acc);
        }
    }
}

/// `y[j] += W x[j]` for the first `count` (≤ [`BLOCK`]) of `x`: a full block at once, a partial one input by
/// input (a block's kernel would do the padding's work too).
#[inline(always)]
fn block_product<const K: usize>(
    w: &[[f32; HIDDEN]; K],
    x: &[[f32; K]; BLOCK],
    y: &mut [[f32; HIDDEN]; BLOCK],
    count: usize,
) {
    if count == BLOCK {
        let [y0, y1, y2, y3] = y;
        product::<K, BLOCK, STRIP>(w, &[&x[0], &x[1], &x[2], &x[3]], &mut [y0, y1, y2, y3]);
    } else {
        for (x, y) in x.iter().zip(y.iter_mut()).take(count) {
            product::<K, 1, HIDDEN>(w, &[x], &mut [y]);
        }
    }
}

const _: () = assert!(BLOCK == 4, "block_product spells out a block of 4");

/// `y_i = W x_i + b` for the first `n` rows, [`BLOCK`] rows at a time.
#[inline(always)]
fn node_products<const N: usize>(
    w: &[[f32; HIDDEN]; HIDDEN],
    x: &[[f32; HIDDEN]; N],
    y: &mut [[f32; HIDDEN]; N],
    n: usize,
    bias: &[f32; HIDDEN],
) {
    for (x_block, y_block) in x[..n].chunks(BLOCK).zip(y[..n].chunks_mut(BLOCK)) {
        let mut xs = [[0.0f32; HIDDEN]; BLOCK];
        xs[..x_block.len()].copy_from_slice(x_block);
        let mut ys = [*bias; BLOCK];
        block_product(w, &xs, &mut ys, x_block.len());
        y_block.copy_from_slice(&ys[..y_block.len()]);
    }
}

/// What a layer's messages are made of: the source rows (`n_j` for layer 1, `h1_j` for layer 2), the edge
/// encoder (layer 1 embeds each edge here: every edge is in exactly one pair) and the parameters. The layer is
/// chosen by the message width `K` ([`Accumulate`]). Plain structs and traits rather than closures, so that all
/// of it is inlined, and compiled for AVX2, in `run_avx2`.
struct LayerInputs<'a, const N: usize> {
    rows: &'a [[f32; HIDDEN]; N],
    edge_w: &'a [[f32; EDGE_HIDDEN]; 2],
    edge_b: &'a [f32; EDGE_HIDDEN],
    params: &'a [f32; PARAM_COUNT],
}

/// One edge's message for a layer with messages of width `K`.
trait Accumulate<const K: usize> {
    /// Offset of relation 0's `HIDDEN × K` weights; relation r's follow at `r · HIDDEN · K`.
    const RELATION_WEIGHTS: usize;

    /// Adds edge `e`'s message to `sum`.
    fn accumulate(&self, e: &Edge, sum: &mut [f32; K]);
}

/// Layer 1 (RGCN⁺): `[n_j ‖ ẽ_ji]`.
impl<const N: usize> Accumulate<CONV1_IN> for LayerInputs<'_, N> {
    const RELATION_WEIGHTS: usize = offset::CONV1_REL;

    #[inline(always)]
    fn accumulate(&self, e: &Edge, sum: &mut [f32; CONV1_IN]) {
        let (node, edge) = sum.split_at_mut(HIDDEN);
        add(node, &self.rows[e.source as usize]);
        add(edge, &encode_edge(self.edge_w, self.edge_b, e.features));
    }
}

/// Layer 2 (RGCN): `h1_j`.
impl<const N: usize> Accumulate<HIDDEN> for LayerInputs<'_, N> {
    const RELATION_WEIGHTS: usize = offset::CONV2_REL;

    #[inline(always)]
    fn accumulate(&self, e: &Edge, sum: &mut [f32; HIDDEN]) {
        add(sum, &self.rows[e.source as usize]);
    }
}

impl<const N: usize> LayerInputs<'_, N> {
    /// `(W_r's columns, mean message)` of one (target, relation) pair with incoming edges `run`.
    #[inline(always)]
    fn message<const K: usize>(&self, relation: usize, run: &[Edge]) -> (&[[f32; HIDDEN]; K], [f32; K])
    where
        Self: Accumulate<K>,
    {
        let mut message = [0.0f32; K];
        for e in run {
            self.accumulate(e, &mut message);
        }
        scale(&mut message, 1.0 / run.len() as f32);
        (columns(self.params, <Self as Accumulate<K>>::RELATION_WEIGHTS + relation * HIDDEN * K), message)
    }
}

/// `acc[targets[j]] += W x[j]` for the first `count` inputs of a block.
#[inline(always)]
fn add_products<const N: usize, const K: usize>(
    w: &[[f32; HIDDEN]; K],
    x: &[[f32; K]; BLOCK],
    targets: &[usize; BLOCK],
    count: usize,
    acc: &mut [[f32; HIDDEN]; N],
) {
    let mut ys = [[0.0f32; HIDDEN]; BLOCK];
    block_product(w, x, &mut ys, count);
    for (&target, y) in targets.iter().zip(&ys).take(count) {
        add(&mut acc[target], y);
    }
}

/// For each relation, the non-empty (target, relation) pairs in blocks of [`BLOCK`]: `acc[target] += W_r ·
/// message` with what `messages` gives. `cursor[t]..end[t]` are target t's incoming edges, sorted by relation;
/// the cursors advance past each relation.
#[inline(always)]
fn for_each_pair_block<const N: usize, const K: usize>(
    edges: &[Edge],
    n: usize,
    cursor: &mut [usize; N],
    end: &[usize; N],
    messages: &LayerInputs<'_, N>,
    acc: &mut [[f32; HIDDEN]; N],
) where
    for<'a> LayerInputs<'a, N>: Accumulate<K>,
{
    for relation in 0..RELATIONS {
        let mut targets = [0usize; BLOCK];
        let mut inputs = [[0.0f32; K]; BLOCK];
        let mut count = 0;
        let mut weights = None;
        for target in 0..n {
            let (start, stop) = (cursor[target], end[target]);
            let mut at = start;
            while at < stop && edges[at].relation.0 as usize == relation {
                at += 1;
            }
            cursor[target] = at;
            if at == start {
                continue;
            }
            let (w, m) = messages.message::<K>(relation, &edges[start..at]);
            weights = Some(w);
            targets[count] = target;
            inputs[count] = m;
            count += 1;
            if count == BLOCK {
                add_products(w, &inputs, &targets, count, acc);
                count = 0;
            }
        }
        if let (Some(w), true) = (weights, count > 0) {
            add_products(w, &inputs, &targets, count, acc);
        }
    }
}

/// `ReLU(W_e g + b_e)` of one edge.
#[inline(always)]
fn encode_edge(w: &[[f32; EDGE_HIDDEN]; 2], b: &[f32; EDGE_HIDDEN], features: [f32; 2]) -> [f32; EDGE_HIDDEN] {
    core::array::from_fn(|i| (b[i] + w[0][i] * features[0] + w[1][i] * features[1]).max(0.0))
}

#[inline(always)]
fn add(acc: &mut [f32], x: &[f32]) {
    for (a, x) in acc.iter_mut().zip(x) {
        *a += x;
    }
}

#[inline(always)]
fn scale(v: &mut [f32], by: f32) {
    v.iter_mut().for_each(|x| *x *= by);
}

/// The `K` columns of a column-major `R × K` matrix at `at` (in range: offsets come from the layout table).
#[inline(always)]
fn columns<const R: usize, const K: usize>(params: &[f32; PARAM_COUNT], at: usize) -> &[[f32; R]; K] {
    match params[at..at + R * K].as_chunks::<R>().0.try_into() {
        Ok(columns) => columns,
        Err(_) => unreachable!("R × K parameters make K columns"),
    }
}

/// The vector of `R` parameters at `at`.
#[inline(always)]
fn column<const R: usize>(params: &[f32; PARAM_COUNT], at: usize) -> &[f32; R] {
    match params[at..at + R].try_into() {
        Ok(column) => column,
        Err(_) => unreachable!("a slice of R parameters"),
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
    fn every_instruction_set_gives_the_same_bits() {
        // `infer` may take the AVX2 build of the kernel; the portable build (what ARM targets run) must give
        // bit-for-bit the same outputs: same operations in the same order, only wider registers.
        let w = weights();
        let map = IntersectionMap::paper();
        let paths = crate::map::paper_paths();
        let vehicles: Vec<Vehicle> = (0..30)
            .map(|i| {
                let path = (i * 5 % 12) as u8;
                let s = 112.0 - (i / 12) as f32 * 18.0 - (i % 3) as f32 * 4.0;
                let (xy, h) = paths[path as usize].pose_at(s);
                let p = if i % 3 == 0 { Powertrain::Electric } else { Powertrain::Petrol };
                Vehicle {
                    id: i,
                    path,
                    s_m: s,
                    xy_m: xy,
                    heading_rad: h,
                    speed_mps: 9.0,
                    accel_mps2: 0.3,
                    powertrain: p,
                }
            })
            .collect();
        let mut g: Graph<32, 992> = Graph::new();
        g.build(&map, &vehicles, 0.3).unwrap();
        assert!(g.edges().len() > 60, "a dense enough scene: {} edges", g.edges().len());
        let mut actor = std::boxed::Box::new(NativeActor::<32>::new(w.view()));
        let (mut dispatched, mut portable) = ([0.0; 32], [0.0; 32]);
        actor.infer(&g, &mut dispatched).unwrap();
        let nodes = g.nodes();
        actor.run_portable(nodes.len(), |slot| nodes[slot].features, g.edges(), g.omega(), &mut portable);
        assert_eq!(dispatched.map(f32::to_bits), portable.map(f32::to_bits));
        assert!(dispatched[..nodes.len()].iter().all(|a| a.is_finite() && *a != 0.0));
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
