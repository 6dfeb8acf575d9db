//! The paper's reward terms and evaluation metrics, written once: training (through `serve`), evaluation
//! and the closed loop all call these functions.
//!
//! - `R_eff` (Sec. 3.2): mean over vehicles of the piecewise speed score of `v / v_lim`.
//! - `R_env`: minus the mean CO₂ rate of the **petrol** vehicles, in units of [`CO2_SCALE_MG_S`]. The same
//!   petrol-only mean is the emission objective of the evaluation (the reference code optimises a petrol mean
//!   but reports an all-vehicle mean; see `shared/reference-implementation.md` §18.7).
//! - `R_saf`: −10 in a step with a collision, −1 when every vehicle stands still, else 0.
//! - `R_ω = ω·R_eff + (1−ω)·R_env + R_saf`.
//! - `Δ_F`: mean travel time of petrol trips minus that of electric trips, per unique trip, seconds.

use serde::Serialize;

/// CO₂ normalisation of `R_env`, mg/s: the reference's 50 g/s. A collision ends an episode, so the penalty
/// must cost more than the discounted emission term of carrying on, or a policy for small ω learns that
/// crashing is the cheapest way out: at γ = 0.99 a petrol mean of 4.5 g/s (measured, ω = 1) costs
/// 4.5/50·100 ≈ 9 < 10. A scale of 5 g/s (both terms of the same order) makes that continuation cost ≈ 90:
/// policies trained with it crash in 6 of 10 episodes at ω = 0 and only ω ≥ 0.9 are collision-free
/// (`training/superseded/co2-5gs/`, docs/training.md).
pub const CO2_SCALE_MG_S: f64 = 50_000.0;
/// A vehicle slower than this counts as standing still, m/s.
pub const STANDSTILL_MPS: f64 = 0.3;
/// Penalty of a step with a collision.
pub const COLLISION_PENALTY: f64 = -10.0;
/// Penalty of a step in which every vehicle stands still.
pub const STANDSTILL_PENALTY: f64 = -1.0;

/// The paper's speed score of one vehicle, `x = v / v_lim`.
pub fn speed_score(x: f64) -> f64 {
    if x <= 0.8 {
        1.25 * x
    } else if x <= 1.0 {
        1.0
    } else {
        6.0 - 5.0 * x
    }
}

/// What the reward needs to know about one vehicle in one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleStep {
    /// Speed, m/s.
    pub speed_mps: f64,
    /// CO₂ emission rate over the step, mg/s (0 for electric vehicles).
    pub co2_mg_s: f64,
    /// Petrol (true) or electric.
    pub petrol: bool,
}

/// The reward vector of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Reward {
    /// Efficiency term.
    pub efficiency: f64,
    /// Environmental term.
    pub environment: f64,
    /// Safety term.
    pub safety: f64,
}

impl Reward {
    /// The paper's reward of one step. An empty network scores 0 on every term.
    pub fn of_step(vehicles: &[VehicleStep], speed_limit_mps: f64, collision: bool) -> Self {
        if vehicles.is_empty() {
            return Reward { safety: if collision { COLLISION_PENALTY } else { 0.0 }, ..Reward::default() };
        }
        let efficiency =
            vehicles.iter().map(|v| speed_score(v.speed_mps / speed_limit_mps)).sum::<f64>() / vehicles.len() as f64;
        let petrol: Vec<f64> = vehicles.iter().filter(|v| v.petrol).map(|v| v.co2_mg_s).collect();
        let environment =
            if petrol.is_empty() { 0.0 } else { -petrol.iter().sum::<f64>() / petrol.len() as f64 / CO2_SCALE_MG_S };
        let all_stopped = vehicles.iter().all(|v| v.speed_mps < STANDSTILL_MPS);
        let safety = if collision {
            COLLISION_PENALTY
        } else if all_stopped {
            STANDSTILL_PENALTY
        } else {
            0.0
        };
        Reward { efficiency, environment, safety }
    }

    /// `R_ω`.
    pub fn scalarised(&self, omega: f64) -> f64 {
        omega * self.efficiency + (1.0 - omega) * self.environment + self.safety
    }
}

/// One completed trip.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Trip {
    /// SUMO vehicle id.
    pub vehicle: String,
    /// Petrol (true) or electric.
    pub petrol: bool,
    /// Planned departure, s (SUMO may insert later; the wait counts as travel time).
    pub planned_depart_s: f64,
    /// Arrival, s.
    pub arrival_s: f64,
    /// CO₂ emitted over the trip, mg.
    pub co2_mg: f64,
}

impl Trip {
    /// Travel time from planned departure to arrival, s.
    pub fn travel_time_s(&self) -> f64 {
        self.arrival_s - self.planned_depart_s
    }
}

/// `Δ_F` over unique trips: mean petrol travel time minus mean electric travel time, s; `None` without a
/// trip of each kind.
pub fn fairness_gap(trips: &[Trip]) -> Option<f64> {
    TripMetrics::of(trips.iter().map(|t| (t.petrol, t.travel_time_s(), t.co2_mg / 1000.0))).fairness_gap_s
}

/// The per-trip figures every summary reports (a run, an ω of the sweep, a baseline), computed in one place so
/// that they are defined alike.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TripMetrics {
    /// Trips.
    pub trips: usize,
    /// Petrol trips.
    pub petrol_trips: usize,
    /// Mean travel time, s.
    pub mean_travel_time_s: Option<f64>,
    /// Mean CO₂ per petrol trip, g.
    pub co2_per_petrol_trip_g: Option<f64>,
    /// `Δ_F`: mean petrol minus mean electric travel time, s.
    pub fairness_gap_s: Option<f64>,
}

impl TripMetrics {
    /// From `(petrol, travel time s, CO₂ g)` per trip; sums run in the given order.
    pub fn of(trips: impl IntoIterator<Item = (bool, f64, f64)>) -> Self {
        let (mut all, mut petrol, mut electric, mut co2) = ((0.0, 0usize), (0.0, 0usize), (0.0, 0usize), 0.0);
        for (is_petrol, time_s, co2_g) in trips {
            all = (all.0 + time_s, all.1 + 1);
            if is_petrol {
                petrol = (petrol.0 + time_s, petrol.1 + 1);
                co2 += co2_g;
            } else {
                electric = (electric.0 + time_s, electric.1 + 1);
            }
        }
        let mean = |(sum, n): (f64, usize)| (n > 0).then(|| sum / n as f64);
        TripMetrics {
            trips: all.1,
            petrol_trips: petrol.1,
            mean_travel_time_s: mean(all),
            co2_per_petrol_trip_g: mean((co2, petrol.1)),
            fairness_gap_s: mean(petrol).zip(mean(electric)).map(|(p, e)| p - e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_score_is_the_papers_piecewise_function() {
        assert_eq!(speed_score(0.0), 0.0);
        assert!((speed_score(0.4) - 0.5).abs() < 1e-12);
        assert_eq!(speed_score(0.9), 1.0);
        assert_eq!(speed_score(1.0), 1.0);
        assert!((speed_score(1.2) - 0.0).abs() < 1e-12);
    }

    #[test]
    fn a_collision_costs_more_than_carrying_on_at_omega_zero() {
        let gamma = 0.99; // the reference's discount (model-export's TD3Config)
        let petrol_mean_mg_s = 4_500.0; // measured mean petrol rate at ω = 1, the hardest driving
        let carrying_on =
            Reward::of_step(&[VehicleStep { speed_mps: 10.0, co2_mg_s: petrol_mean_mg_s, petrol: true }], 13.89, false)
                .scalarised(0.0)
                / (1.0 - gamma);
        assert!(COLLISION_PENALTY < carrying_on, "collision {COLLISION_PENALTY} vs carrying on forever {carrying_on}");
    }

    #[test]
    fn reward_terms_by_hand() {
        let v = [
            VehicleStep { speed_mps: 13.89 * 0.4, co2_mg_s: 2000.0, petrol: true },
            VehicleStep { speed_mps: 13.89, co2_mg_s: 4000.0, petrol: true },
            VehicleStep { speed_mps: 0.0, co2_mg_s: 0.0, petrol: false },
        ];
        let r = Reward::of_step(&v, 13.89, false);
        assert!((r.efficiency - (0.5 + 1.0 + 0.0) / 3.0).abs() < 1e-9);
        assert!((r.environment + 3000.0 / CO2_SCALE_MG_S).abs() < 1e-12, "electric cars do not dilute the mean");
        assert_eq!(r.safety, 0.0);
        assert!((r.scalarised(0.25) - (0.25 * r.efficiency + 0.75 * r.environment)).abs() < 1e-12);
        let stopped = [VehicleStep { speed_mps: 0.1, co2_mg_s: 1500.0, petrol: true }];
        assert_eq!(Reward::of_step(&stopped, 13.89, false).safety, STANDSTILL_PENALTY);
        assert_eq!(Reward::of_step(&stopped, 13.89, true).safety, COLLISION_PENALTY);
        assert_eq!(Reward::of_step(&[], 13.89, false), Reward::default());
    }

    #[test]
    fn fairness_gap_is_per_trip() {
        let trip = |petrol, t| Trip {
            vehicle: String::new(),
            petrol,
            planned_depart_s: 10.0,
            arrival_s: 10.0 + t,
            co2_mg: 0.0,
        };
        let trips = [trip(true, 20.0), trip(true, 30.0), trip(false, 18.0)];
        assert!((fairness_gap(&trips).unwrap() - 7.0).abs() < 1e-12);
        assert_eq!(fairness_gap(&trips[..2]), None);
    }

    #[test]
    fn trip_metrics_by_hand() {
        let m = TripMetrics::of([(true, 20.0, 30.0), (false, 10.0, 0.0), (true, 30.0, 50.0)]);
        assert_eq!((m.trips, m.petrol_trips), (3, 2));
        assert_eq!(
            (m.mean_travel_time_s, m.co2_per_petrol_trip_g, m.fairness_gap_s),
            (Some(20.0), Some(40.0), Some(15.0))
        );
        assert_eq!(TripMetrics::of([]), TripMetrics::default());
        assert_eq!(TripMetrics::of([(false, 5.0, 0.0)]).co2_per_petrol_trip_g, None);
    }
}
