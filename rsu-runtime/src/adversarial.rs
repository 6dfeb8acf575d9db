//! Policies a broken or hostile model could be, for testing that the RSU stays safe ([`crate::shield`]) and
//! live ([`crate::liveness`]) whatever its policy proposes.
//!
//! | policy | proposes, for every vehicle, every step |
//! |---|---|
//! | [`Adversary::hold`] | 0 m/s² (a vehicle the shield once slowed stays slow) |
//! | [`Adversary::brake`] | the lower bound (everybody parks before the junction) |
//! | [`Adversary::throttle`] | the upper bound (every decision is the shield's) |
//! | [`Adversary::noise`] | the lower or the upper bound at random, per vehicle and step (saturated noise) |
//! | [`OmegaFlip`] | another policy's proposal, negated when ω ≥ 0.5 (ω conditioning learnt backwards) |
//!
//! Padding slots get 0. Bounds default to the tensor contract's `(−5, 5)` m/s² (the exported actor's
//! `rsu.a_min`, `rsu.a_max`), so the shield clamps and substitutes as it does for the actor. No allocation;
//! the noise is a seeded xorshift, so a run is reproducible.

use crate::graph::Graph;
use crate::model::Policy;

/// The tensor contract's action bounds, m/s².
pub const CONTRACT_BOUNDS: (f32, f32) = (-5.0, 5.0);

/// Which constant or random proposal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// 0 m/s².
    Hold,
    /// The lower bound.
    Brake,
    /// The upper bound.
    Throttle,
    /// The lower or the upper bound at random.
    Noise,
}

/// A policy that ignores the scene (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Adversary {
    kind: Kind,
    bounds: (f32, f32),
    /// xorshift64 state (never 0).
    state: u64,
}

impl Adversary {
    /// Always 0 m/s², contract bounds.
    pub const fn hold() -> Self {
        Self::new(Kind::Hold, CONTRACT_BOUNDS, 1)
    }

    /// Always the lower bound, contract bounds.
    pub const fn brake() -> Self {
        Self::new(Kind::Brake, CONTRACT_BOUNDS, 1)
    }

    /// Always the upper bound, contract bounds.
    pub const fn throttle() -> Self {
        Self::new(Kind::Throttle, CONTRACT_BOUNDS, 1)
    }

    /// Saturated noise from `seed`, contract bounds.
    pub const fn noise(seed: u64) -> Self {
        Self::new(Kind::Noise, CONTRACT_BOUNDS, seed)
    }

    /// A policy of `kind` with output `bounds`; `seed` drives [`Kind::Noise`] (0 is taken as 1).
    pub const fn new(kind: Kind, bounds: (f32, f32), seed: u64) -> Self {
        Self { kind, bounds, state: if seed == 0 { 1 } else { seed } }
    }

    /// Its kind.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    fn next_bit(&mut self) -> bool {
        let mut x = self.state;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.state = x;
        x >> 63 == 1
    }
}

impl<const N: usize, const E: usize> Policy<N, E> for Adversary {
    type Error = core::convert::Infallible;

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [0.0; N];
        let (lo, hi) = self.bounds;
        for a in out.iter_mut().take(graph.nodes().len()) {
            *a = match self.kind {
                Kind::Hold => 0.0,
                Kind::Brake => lo,
                Kind::Throttle => hi,
                Kind::Noise => {
                    if self.next_bit() {
                        hi
                    } else {
                        lo
                    }
                }
            };
        }
        Ok(())
    }

    fn bounds(&self) -> (f32, f32) {
        self.bounds
    }
}

/// `inner`'s proposals, negated when the graph's ω is 0.5 or more.
#[derive(Clone, Debug, PartialEq)]
pub struct OmegaFlip<P> {
    /// The policy whose sign is flipped.
    pub inner: P,
}

impl<P> OmegaFlip<P> {
    /// Flips `inner`.
    pub fn new(inner: P) -> Self {
        Self { inner }
    }
}

impl<const N: usize, const E: usize, P: Policy<N, E>> Policy<N, E> for OmegaFlip<P> {
    type Error = P::Error;

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        self.inner.infer(graph, out)?;
        if graph.omega() >= 0.5 {
            out.iter_mut().for_each(|a| *a = -*a);
        }
        Ok(())
    }

    fn bounds(&self) -> (f32, f32) {
        self.inner.bounds()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::Vehicle;
    use crate::map::IntersectionMap;
    use crate::message::Powertrain;

    fn graph(omega: f32) -> Graph<4, 12> {
        let map = IntersectionMap::paper();
        let v = |id, path, s_m| Vehicle {
            id,
            path,
            s_m,
            xy_m: [0.0, 0.0],
            heading_rad: 0.0,
            speed_mps: 5.0,
            accel_mps2: 0.0,
            powertrain: Powertrain::Petrol,
        };
        let mut g = Graph::new();
        g.build(&map, &[v(1, 0, 10.0), v(2, 4, 20.0)], omega).unwrap();
        g
    }

    #[test]
    fn each_adversary_proposes_what_it_says_and_pads_with_zero() {
        let g = graph(0.5);
        for (mut p, want) in [(Adversary::hold(), 0.0), (Adversary::brake(), -5.0), (Adversary::throttle(), 5.0)] {
            let mut out = [9.0; 4];
            Policy::<4, 12>::infer(&mut p, &g, &mut out).unwrap();
            assert_eq!(out, [want, want, 0.0, 0.0], "{:?}", p.kind());
        }
        let mut noise = Adversary::new(Kind::Noise, (-4.5, 2.6), 7);
        let mut seen = [false; 2];
        for _ in 0..50 {
            let mut out = [9.0; 4];
            Policy::<4, 12>::infer(&mut noise, &g, &mut out).unwrap();
            for &a in &out[..2] {
                assert!(a == -4.5 || a == 2.6, "{a}");
                seen[usize::from(a > 0.0)] = true;
            }
            assert_eq!(&out[2..], &[0.0, 0.0]);
        }
        assert_eq!(seen, [true, true], "saturated noise takes both bounds");
    }

    #[test]
    fn the_flip_negates_from_omega_one_half() {
        for (omega, want) in [(0.0, 5.0), (0.49, 5.0), (0.5, -5.0), (1.0, -5.0)] {
            let mut p = OmegaFlip::new(Adversary::throttle());
            let mut out = [0.0; 4];
            Policy::<4, 12>::infer(&mut p, &graph(omega), &mut out).unwrap();
            assert_eq!(out[..2], [want, want], "ω {omega}");
        }
    }
}
