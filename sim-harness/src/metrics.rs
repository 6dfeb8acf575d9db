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
//! - Served demand ([`ServedDemand`]): offered, departed and arrived vehicles, and the wait of those still
//!   queued to enter, so that a policy which starves the junction cannot look fast on its finished trips.

use serde::{Deserialize, Serialize};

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
    /// The movement, as a map path id: 3·approach + turn (`scenario::movement` names it).
    pub path: u8,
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

/// Served against offered demand at the end of a run. A travel time counts only the trips that finished, so a
/// policy that lets few vehicles in looks fast on them; this counts the rest: the vehicles due to enter that
/// never did, and how long they have waited.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ServedDemand {
    /// Vehicles due to enter by the end of the run (planned departure at or before it): the offered demand.
    pub offered: usize,
    /// Of them, those that entered the network.
    pub departed: usize,
    /// Completed trips (collided vehicles excluded).
    pub arrived: usize,
    /// Offered vehicles still waiting to enter at the end.
    pub waiting_to_enter: usize,
    /// Σ over those of the wait since their planned departure, s.
    pub waiting_delay_sum_s: f64,
}

impl ServedDemand {
    /// At `end_s`, from each planned vehicle's `(planned departure s, entered)` and the completed trips.
    pub fn at_end(end_s: f64, planned: impl IntoIterator<Item = (f64, bool)>, arrived: usize) -> Self {
        let mut served = ServedDemand { arrived, ..ServedDemand::default() };
        for (depart_s, entered) in planned {
            if entered {
                served.offered += 1;
                served.departed += 1;
            } else if depart_s <= end_s {
                served.offered += 1;
                served.waiting_to_enter += 1;
                served.waiting_delay_sum_s += end_s - depart_s;
            }
        }
        served
    }

    /// Completed trips over offered vehicles (`None` when none was offered).
    pub fn served_fraction(&self) -> Option<f64> {
        (self.offered > 0).then(|| self.arrived as f64 / self.offered as f64)
    }

    /// Mean wait of the vehicles still waiting to enter, s (`None` when none waits).
    pub fn mean_waiting_delay_s(&self) -> Option<f64> {
        (self.waiting_to_enter > 0).then(|| self.waiting_delay_sum_s / self.waiting_to_enter as f64)
    }
}

impl core::ops::Add for ServedDemand {
    type Output = ServedDemand;

    /// Pools two runs (episodes of one ω, say).
    fn add(self, other: ServedDemand) -> ServedDemand {
        ServedDemand {
            offered: self.offered + other.offered,
            departed: self.departed + other.departed,
            arrived: self.arrived + other.arrived,
            waiting_to_enter: self.waiting_to_enter + other.waiting_to_enter,
            waiting_delay_sum_s: self.waiting_delay_sum_s + other.waiting_delay_sum_s,
        }
    }
}

impl core::iter::Sum for ServedDemand {
    fn sum<I: Iterator<Item = ServedDemand>>(iter: I) -> ServedDemand {
        iter.fold(ServedDemand::default(), core::ops::Add::add)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn served_demand_counts_the_queue_that_never_entered() {
        // Due by t = 100: three entered, two still queued (planned at 40 and 90 s); one planned after the end.
        let planned = [(0.0, true), (10.0, true), (20.0, true), (40.0, false), (90.0, false), (150.0, false)];
        let served = ServedDemand::at_end(100.0, planned, 2);
        assert_eq!((served.offered, served.departed, served.arrived, served.waiting_to_enter), (5, 3, 2, 2));
        assert_eq!(served.mean_waiting_delay_s(), Some((60.0 + 10.0) / 2.0));
        assert_eq!(served.served_fraction(), Some(0.4));
        let pooled: ServedDemand = [served, ServedDemand::at_end(5.0, [(1.0, true)], 1)].into_iter().sum();
        assert_eq!((pooled.offered, pooled.arrived, pooled.waiting_to_enter), (6, 3, 2));
        let idle = ServedDemand::at_end(10.0, [], 0);
        assert_eq!((idle.served_fraction(), idle.mean_waiting_delay_s()), (None, None));
    }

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
            path: 0,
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
