//! Subscription results and the per-step view of them ([`StepResult`]).

use std::collections::BTreeMap;

use crate::codec::{Label, Reader, Value};
use crate::error::{Result, TraciError};
use crate::ids::{cmd, simulation, types, vehicle};

/// One variable of a subscription result: the value, or SUMO's error text for that variable.
pub type VarValue = core::result::Result<Value, String>;

/// One subscription result as it arrives after a subscription command or inside a step response.
#[derive(Clone, Debug, PartialEq)]
pub enum SubscriptionResult {
    /// A variable subscription (response ids 0xe0–0xef).
    Variable {
        /// Response id, e.g. 0xeb for the simulation domain.
        response: u8,
        /// The subscribed object.
        object: String,
        /// (variable, value) in the order subscribed.
        vars: Vec<(u8, VarValue)>,
    },
    /// A context subscription (response ids 0x90–0x9f).
    Context {
        /// Response id, e.g. 0x99 for a junction context.
        response: u8,
        /// The ego object (junction or vehicle).
        ego: String,
        /// Domain of the objects reported (0xa4 = vehicles).
        domain: u8,
        /// (object id, its variables), in SUMO's order.
        objects: Vec<(String, Vec<(u8, VarValue)>)>,
    },
}

/// Reads one variable's status and value. `simulation_domain` selects the special reading of the collision
/// details (0x23), whose compound element count SUMO 1.28 writes wrongly.
fn var_value(r: &mut Reader<'_>, var: u8, simulation_domain: bool, what: &str) -> Result<VarValue> {
    let status = r.u8(what)?;
    if status != super::ids::status::OK {
        // SUMO writes the error text as a typed string.
        let v = r.value(what)?;
        return Ok(Err(match v {
            Value::String(s) => s,
            other => format!("error status 0x{status:02x} with a {} value", other.type_name()),
        }));
    }
    if simulation_domain && var == simulation::COLLISIONS {
        return collisions_value(r, what).map(Ok);
    }
    r.value(what).map(Ok)
}

/// The collision details value: compound type id, an element count, a typed int n and n × 9 typed values.
/// SUMO 1.28 announces 1 + 4·n elements although it writes 1 + 9·n, so the count is not trusted; the
/// values are returned flattened as a compound of 1 + 9·n elements.
fn collisions_value(r: &mut Reader<'_>, what: &str) -> Result<Value> {
    let type_id = r.u8(what)?;
    if type_id != types::COMPOUND {
        return Err(TraciError::protocol(format!(
            "{what}: collision details of type 0x{type_id:02x}, expected a compound"
        )));
    }
    let _announced = r.i32(what)?;
    let n = match r.value(what)? {
        Value::Int(n) if n >= 0 => n as usize,
        other => {
            return Err(TraciError::protocol(format!(
                "{what}: collision count {other:?}, expected a non-negative int"
            )));
        }
    };
    // Each collision takes at least 9 type bytes plus contents.
    if n.saturating_mul(9 * 5) > r.remaining() {
        return Err(TraciError::protocol(format!(
            "{what}: {n} collisions announced, only {} bytes left",
            r.remaining()
        )));
    }
    let mut items = Vec::with_capacity(1 + 9 * n);
    items.push(Value::Int(n as i32));
    for _ in 0..9 * n {
        items.push(r.value(what)?);
    }
    Ok(Value::Compound(items))
}

/// Reads one subscription result command (its header included).
pub fn read_subscription_result(r: &mut Reader<'_>) -> Result<SubscriptionResult> {
    let (id, _declared_len) = r.command_header("subscription result")?;
    // The declared length is not relied upon (a wrong extended length was reported for context
    // responses, eclipse-sumo/sumo#10108): fields are read in sequence and the outer length decides.
    match id {
        0xe0..=0xef => {
            let label = Label::new("variable subscription result", id);
            let what = label.as_str();
            let object = r.string(what)?;
            let n = r.u8(what)?;
            let simulation_domain = id == cmd::SUBSCRIBE_SIMULATION + cmd::RESPONSE_OFFSET;
            let mut vars = Vec::with_capacity(n as usize);
            for _ in 0..n {
                let var = r.u8(what)?;
                vars.push((var, var_value(r, var, simulation_domain, what)?));
            }
            Ok(SubscriptionResult::Variable { response: id, object, vars })
        }
        0x90..=0x9f => {
            let label = Label::new("context subscription result", id);
            let what = label.as_str();
            let ego = r.string(what)?;
            let domain = r.u8(what)?;
            let n_vars = r.u8(what)?;
            let n_objects = r.i32(what)?;
            let n_objects = usize::try_from(n_objects)
                .map_err(|_| TraciError::protocol(format!("{what}: negative object count {n_objects}")))?;
            // Each object takes at least a 4-byte id length and 3 bytes per variable.
            if n_objects.saturating_mul(4 + 3 * n_vars as usize) > r.remaining() {
                return Err(TraciError::protocol(format!(
                    "{what}: {n_objects} objects announced, only {} bytes left",
                    r.remaining()
                )));
            }
            let simulation_domain = domain == cmd::GET_SIMULATION;
            let mut objects = Vec::with_capacity(n_objects);
            for _ in 0..n_objects {
                let object = r.string(what)?;
                let mut vars = Vec::with_capacity(n_vars as usize);
                for _ in 0..n_vars {
                    let var = r.u8(what)?;
                    vars.push((var, var_value(r, var, simulation_domain, what)?));
                }
                objects.push((object, vars));
            }
            Ok(SubscriptionResult::Context { response: id, ego, domain, objects })
        }
        other => {
            Err(TraciError::protocol(format!("unexpected command 0x{other:02x} where a subscription result was due")))
        }
    }
}

/// The vehicle variables [`VehicleVars`] has fields for, in a sensible subscription order.
pub const VEHICLE_VARS: &[u8] = &[
    vehicle::SPEED,
    vehicle::ACCELERATION,
    vehicle::POSITION,
    vehicle::ANGLE,
    vehicle::LANE_POSITION,
    vehicle::ROAD_ID,
    vehicle::LANE_ID,
    vehicle::ROUTE_ID,
    vehicle::TYPE_ID,
    vehicle::EMISSION_CLASS,
    vehicle::CO2_EMISSION,
    vehicle::ELECTRICITY_CONSUMPTION,
    vehicle::LENGTH,
];

/// The subscribed variables of one vehicle at the end of a step. A field is `None` when it was not
/// subscribed.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VehicleVars {
    /// 0x40, m/s.
    pub speed: Option<f64>,
    /// 0x72, m/s² over the last step.
    pub acceleration: Option<f64>,
    /// 0x42, front-bumper centre (x, y), m.
    pub position: Option<(f64, f64)>,
    /// 0x43, navigational degrees (0 = north, clockwise).
    pub angle: Option<f64>,
    /// 0x56, m from the lane's start.
    pub lane_position: Option<f64>,
    /// 0x50.
    pub road_id: Option<String>,
    /// 0x51 (internal junction lanes start with ':').
    pub lane_id: Option<String>,
    /// 0x53.
    pub route_id: Option<String>,
    /// 0x4f.
    pub type_id: Option<String>,
    /// 0x4a, e.g. "HBEFA4/PC_petrol_Euro-4".
    pub emission_class: Option<String>,
    /// 0x60, mg/s averaged over the last step.
    pub co2: Option<f64>,
    /// 0x71, Wh/s over the last step.
    pub electricity: Option<f64>,
    /// 0x44, m.
    pub length: Option<f64>,
    /// Subscribed variables without a field of their own.
    pub other: Vec<(u8, Value)>,
    /// Variables SUMO answered with an error, with its text.
    pub errors: Vec<(u8, String)>,
}

fn expect_f64(var: u8, v: Value, object: &str) -> Result<f64> {
    match v {
        Value::Double(d) => Ok(d),
        other => Err(TraciError::protocol(format!(
            "vehicle '{object}' variable 0x{var:02x}: expected a double, got a {}",
            other.type_name()
        ))),
    }
}

fn expect_string(var: u8, v: Value, object: &str) -> Result<String> {
    match v {
        Value::String(s) => Ok(s),
        other => Err(TraciError::protocol(format!(
            "vehicle '{object}' variable 0x{var:02x}: expected a string, got a {}",
            other.type_name()
        ))),
    }
}

impl VehicleVars {
    /// Sorts a vehicle's subscription variables into the fields; a value of the wrong type is a protocol
    /// error.
    pub fn from_vars(object: &str, vars: Vec<(u8, VarValue)>) -> Result<Self> {
        let mut out = VehicleVars::default();
        for (var, value) in vars {
            let value = match value {
                Ok(v) => v,
                Err(text) => {
                    out.errors.push((var, text));
                    continue;
                }
            };
            match var {
                vehicle::SPEED => out.speed = Some(expect_f64(var, value, object)?),
                vehicle::ACCELERATION => out.acceleration = Some(expect_f64(var, value, object)?),
                vehicle::ANGLE => out.angle = Some(expect_f64(var, value, object)?),
                vehicle::LANE_POSITION => out.lane_position = Some(expect_f64(var, value, object)?),
                vehicle::CO2_EMISSION => out.co2 = Some(expect_f64(var, value, object)?),
                vehicle::ELECTRICITY_CONSUMPTION => out.electricity = Some(expect_f64(var, value, object)?),
                vehicle::LENGTH => out.length = Some(expect_f64(var, value, object)?),
                vehicle::ROAD_ID => out.road_id = Some(expect_string(var, value, object)?),
                vehicle::LANE_ID => out.lane_id = Some(expect_string(var, value, object)?),
                vehicle::ROUTE_ID => out.route_id = Some(expect_string(var, value, object)?),
                vehicle::TYPE_ID => out.type_id = Some(expect_string(var, value, object)?),
                vehicle::EMISSION_CLASS => out.emission_class = Some(expect_string(var, value, object)?),
                vehicle::POSITION => match value {
                    Value::Position2D(x, y) => out.position = Some((x, y)),
                    other => {
                        return Err(TraciError::protocol(format!(
                            "vehicle '{object}' position: expected a 2D position, got a {}",
                            other.type_name()
                        )));
                    }
                },
                _ => out.other.push((var, value)),
            }
        }
        Ok(out)
    }
}

/// One collision record (simulation variable 0x23).
#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    /// The vehicle that caused the collision.
    pub collider: String,
    /// The other vehicle.
    pub victim: String,
    /// Collider's type id.
    pub collider_type: String,
    /// Victim's type id.
    pub victim_type: String,
    /// Collider's speed, m/s.
    pub collider_speed: f64,
    /// Victim's speed, m/s.
    pub victim_speed: f64,
    /// "collision" (same lane), "frontal", "junction", "swap", …
    pub kind: String,
    /// Lane of the collision (an internal lane such as ":C_13_0" on a junction).
    pub lane: String,
    /// Position on that lane, m.
    pub pos: f64,
}

impl Collision {
    /// Decodes the collision-details value (as produced by [`read_subscription_result`]).
    pub fn list_from_value(value: Value) -> Result<Vec<Collision>> {
        let Value::Compound(items) = value else {
            return Err(TraciError::protocol(format!(
                "collision details: a {} instead of a compound",
                value.type_name()
            )));
        };
        let mut it = items.into_iter();
        let n = match it.next() {
            Some(Value::Int(n)) if n >= 0 => n as usize,
            other => return Err(TraciError::protocol(format!("collision details: count {other:?}"))),
        };
        let bad = |field: &str, v: Option<Value>| {
            TraciError::protocol(format!("collision details: field '{field}' is {v:?}, not of the expected type"))
        };
        let string = |it: &mut std::vec::IntoIter<Value>, field: &str| match it.next() {
            Some(Value::String(s)) => Ok(s),
            v => Err(bad(field, v)),
        };
        let mut list = Vec::with_capacity(n.min(1024));
        for _ in 0..n {
            let collider = string(&mut it, "collider")?;
            let victim = string(&mut it, "victim")?;
            let collider_type = string(&mut it, "colliderType")?;
            let victim_type = string(&mut it, "victimType")?;
            let collider_speed = match it.next() {
                Some(Value::Double(d)) => d,
                v => return Err(bad("colliderSpeed", v)),
            };
            let victim_speed = match it.next() {
                Some(Value::Double(d)) => d,
                v => return Err(bad("victimSpeed", v)),
            };
            let kind = string(&mut it, "type")?;
            let lane = string(&mut it, "lane")?;
            let pos = match it.next() {
                Some(Value::Double(d)) => d,
                v => return Err(bad("pos", v)),
            };
            list.push(Collision {
                collider,
                victim,
                collider_type,
                victim_type,
                collider_speed,
                victim_speed,
                kind,
                lane,
                pos,
            });
        }
        if let Some(extra) = it.next() {
            return Err(TraciError::protocol(format!("collision details: unexpected extra value {extra:?}")));
        }
        Ok(list)
    }
}

/// What one simulation step produced.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepResult {
    /// Simulation time at the end of the step, s (from the simulation subscription to 0x66 that the client
    /// keeps).
    pub time: f64,
    /// Vehicles of the junction context subscription, by id.
    pub vehicles: BTreeMap<String, VehicleVars>,
    /// Vehicles inserted in this step (simulation subscription to 0x74).
    pub departed: Vec<String>,
    /// Vehicles that left the network in this step (0x7a).
    pub arrived: Vec<String>,
    /// Vehicles in a collision that started in this step (0x81).
    pub colliding: Vec<String>,
    /// Collision records of this step (0x23; under `--collision.action warn` repeated while vehicles overlap).
    pub collisions: Vec<Collision>,
    /// Simulation variables subscribed besides those above.
    pub simulation_other: Vec<(u8, Value)>,
    /// Subscription results not from the junction context or simulation subscription.
    pub other: Vec<SubscriptionResult>,
}

impl StepResult {
    /// Sorts subscription results into the step's fields. `junction` is the ego of the junction context
    /// subscription whose vehicles go into [`StepResult::vehicles`].
    pub fn absorb(&mut self, results: Vec<SubscriptionResult>, junction: Option<&str>) -> Result<()> {
        let junction_response = cmd::SUBSCRIBE_JUNCTION_CONTEXT + cmd::RESPONSE_OFFSET;
        let simulation_response = cmd::SUBSCRIBE_SIMULATION + cmd::RESPONSE_OFFSET;
        for result in results {
            match result {
                SubscriptionResult::Context { response, ego, domain, objects }
                    if response == junction_response
                        && domain == super::ids::domain::VEHICLE
                        && Some(ego.as_str()) == junction =>
                {
                    for (id, vars) in objects {
                        let v = VehicleVars::from_vars(&id, vars)?;
                        self.vehicles.insert(id, v);
                    }
                }
                SubscriptionResult::Variable { response, object: _, vars } if response == simulation_response => {
                    for (var, value) in vars {
                        let value = value.map_err(|text| {
                            TraciError::protocol(format!("simulation variable 0x{var:02x} answered with error: {text}"))
                        })?;
                        let list = |v: Value, name: &str| match v {
                            Value::StringList(l) => Ok(l),
                            other => Err(TraciError::protocol(format!(
                                "simulation {name}: expected a stringList, got a {}",
                                other.type_name()
                            ))),
                        };
                        match var {
                            simulation::DEPARTED_IDS => self.departed = list(value, "departed IDs")?,
                            simulation::ARRIVED_IDS => self.arrived = list(value, "arrived IDs")?,
                            simulation::COLLIDING_VEHICLES_IDS => self.colliding = list(value, "colliding IDs")?,
                            simulation::COLLISIONS => self.collisions = Collision::list_from_value(value)?,
                            simulation::TIME => match value {
                                Value::Double(t) => self.time = t,
                                other => {
                                    return Err(TraciError::protocol(format!(
                                        "simulation time: expected a double, got a {}",
                                        other.type_name()
                                    )));
                                }
                            },
                            _ => self.simulation_other.push((var, value)),
                        }
                    }
                }
                other => self.other.push(other),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::codec::{put_command, put_i32, put_string, put_string_list, put_u8};
    use super::*;

    /// The step-response tail SUMO 1.28 sent for the crossing collision of two vehicles (captured):
    /// a simulation subscription result with collisions, colliding IDs and time.
    const CAPTURED: &str = "0000000082eb000000000323000f0000000509000000010c00000001730c00000001770c00000003636172\
                            0c000000036361720b402bc7ae147ae1480b402bc7ae147ae1480c000000086a756e6374696f6e0c000000\
                            063a435f375f300b4022a22291fb3f8781000e000000020000000177000000017366000b401e666666666666";

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    #[test]
    fn captured_collision_result_parses_despite_the_wrong_compound_count() {
        let bytes = hex(CAPTURED);
        let mut r = Reader::new(&bytes);
        let result = read_subscription_result(&mut r).unwrap();
        r.expect_end("captured").unwrap();
        let mut step = StepResult::default();
        step.absorb(vec![result], None).unwrap();
        assert_eq!(step.colliding, ["w", "s"]);
        assert_eq!(step.collisions.len(), 1);
        let c = &step.collisions[0];
        assert_eq!((c.collider.as_str(), c.victim.as_str(), c.kind.as_str()), ("s", "w", "junction"));
        assert_eq!(c.lane, ":C_7_0");
        assert!((c.collider_speed - 13.89).abs() < 1e-9);
        assert_eq!(step.time, 7.6);
        assert!(step.simulation_other.is_empty());
    }

    fn context_result(objects: &[(&str, f64, &str)]) -> Vec<u8> {
        let mut out = Vec::new();
        put_command(&mut out, 0x99, |o| {
            put_string(o, "C")?;
            put_u8(o, 0xa4);
            put_u8(o, 2);
            put_i32(o, objects.len() as i32);
            for (id, speed, road) in objects {
                put_string(o, id)?;
                put_u8(o, vehicle::SPEED);
                put_u8(o, 0);
                Value::Double(*speed).encode(o)?;
                put_u8(o, vehicle::ROAD_ID);
                put_u8(o, 0);
                Value::String(road.to_string()).encode(o)?;
            }
            Ok(())
        })
        .unwrap();
        out
    }

    #[test]
    fn context_result_becomes_vehicles() {
        let bytes = context_result(&[("a", 1.0, "S2C"), ("b", 2.0, "C2N")]);
        let mut r = Reader::new(&bytes);
        let result = read_subscription_result(&mut r).unwrap();
        r.expect_end("context").unwrap();
        let mut step = StepResult::default();
        step.absorb(vec![result.clone()], Some("C")).unwrap();
        assert_eq!(step.vehicles.len(), 2);
        assert_eq!(step.vehicles["b"].speed, Some(2.0));
        assert_eq!(step.vehicles["a"].road_id.as_deref(), Some("S2C"));
        // Another junction's result is kept aside.
        let mut step = StepResult::default();
        step.absorb(vec![result], Some("D")).unwrap();
        assert!(step.vehicles.is_empty());
        assert_eq!(step.other.len(), 1);
    }

    #[test]
    fn truncated_or_corrupt_results_are_protocol_errors() {
        let mut samples = vec![hex(CAPTURED), context_result(&[("a", 1.0, "S2C"), ("bb", 2.0, "C2N")])];
        let mut var = Vec::new();
        put_command(&mut var, 0xeb, |o| {
            put_string(o, "")?;
            put_u8(o, 1);
            put_u8(o, simulation::DEPARTED_IDS);
            put_u8(o, 0);
            put_u8(o, types::STRING_LIST);
            put_string_list(o, &["x", "y"])
        })
        .unwrap();
        samples.push(var);
        for bytes in samples {
            for cut in 0..bytes.len() {
                let r = read_subscription_result(&mut Reader::new(&bytes[..cut]));
                assert!(matches!(r, Err(TraciError::Protocol(_))), "cut at {cut}: {r:?}");
            }
            for i in 0..bytes.len() {
                for flip in [0x01u8, 0x80, 0xFF] {
                    let mut b = bytes.clone();
                    b[i] ^= flip;
                    // Must not panic; may succeed with other values.
                    if let Ok(result) = read_subscription_result(&mut Reader::new(&b)) {
                        let _ = StepResult::default().absorb(vec![result], Some("C"));
                    }
                }
            }
        }
    }

    #[test]
    fn wrong_types_are_named() {
        let vars = vec![(vehicle::SPEED, Ok(Value::String("fast".into())))];
        let err = VehicleVars::from_vars("v", vars).unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("0x40") && m.contains("'v'")), "{err}");
        let vars = vec![(vehicle::CO2_EMISSION, Err("no emissions".to_string())), (0x99, Ok(Value::Int(3)))];
        let v = VehicleVars::from_vars("v", vars).unwrap();
        assert_eq!(v.errors, [(vehicle::CO2_EMISSION, "no emissions".to_string())]);
        assert_eq!(v.other, [(0x99, Value::Int(3))]);
        let err = Collision::list_from_value(Value::Compound(vec![Value::Int(1), Value::Double(0.0)])).unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("collider")), "{err}");
    }
}
