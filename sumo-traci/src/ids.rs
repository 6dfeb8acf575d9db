//! Numeric identifiers of TraCI API version 22 (SUMO 1.28) that this client uses.

/// Command ids.
pub mod cmd {
    /// getVersion.
    pub const GET_VERSION: u8 = 0x00;
    /// simulationStep (body: f64 target time, 0 = one step).
    pub const SIMULATION_STEP: u8 = 0x02;
    /// close.
    pub const CLOSE: u8 = 0x7F;
    /// Get a vehicle variable.
    pub const GET_VEHICLE: u8 = 0xa4;
    /// Get a route variable.
    pub const GET_ROUTE: u8 = 0xa6;
    /// Get a junction variable.
    pub const GET_JUNCTION: u8 = 0xa9;
    /// Get a simulation variable.
    pub const GET_SIMULATION: u8 = 0xab;
    /// Set a vehicle variable.
    pub const SET_VEHICLE: u8 = 0xc4;
    /// Set a simulation variable.
    pub const SET_SIMULATION: u8 = 0xcb;
    /// Vehicle variable subscription.
    pub const SUBSCRIBE_VEHICLE: u8 = 0xd4;
    /// Simulation variable subscription.
    pub const SUBSCRIBE_SIMULATION: u8 = 0xdb;
    /// Vehicle (ego) context subscription.
    pub const SUBSCRIBE_VEHICLE_CONTEXT: u8 = 0x84;
    /// Junction (ego) context subscription.
    pub const SUBSCRIBE_JUNCTION_CONTEXT: u8 = 0x89;
    /// Offset from a get command to its response id (0xa4 → 0xb4), and from a variable subscription to its
    /// response id (0xd4 → 0xe4), and from a context subscription to its response id (0x89 → 0x99).
    pub const RESPONSE_OFFSET: u8 = 0x10;
}

/// Vehicle variables (get 0xa4 / set 0xc4 / subscriptions).
pub mod vehicle {
    /// ID list (stringList).
    pub const ID_LIST: u8 = 0x00;
    /// Number of vehicles (int).
    pub const ID_COUNT: u8 = 0x01;
    /// slowDown (set; compound of speed and duration).
    pub const SLOW_DOWN: u8 = 0x14;
    /// Speed, m/s (double); as a set command the speed to hold, −1 to release.
    pub const SPEED: u8 = 0x40;
    /// Position of the front bumper's centre, m (2D position).
    pub const POSITION: u8 = 0x42;
    /// Angle, navigational degrees (double).
    pub const ANGLE: u8 = 0x43;
    /// Length, m (double).
    pub const LENGTH: u8 = 0x44;
    /// Emission class (string).
    pub const EMISSION_CLASS: u8 = 0x4a;
    /// Type id (string).
    pub const TYPE_ID: u8 = 0x4f;
    /// Road (edge) id (string).
    pub const ROAD_ID: u8 = 0x50;
    /// Lane id (string).
    pub const LANE_ID: u8 = 0x51;
    /// Lane index (int).
    pub const LANE_INDEX: u8 = 0x52;
    /// Route id (string).
    pub const ROUTE_ID: u8 = 0x53;
    /// Route edges (stringList).
    pub const EDGES: u8 = 0x54;
    /// Position on the lane, m from its start (double).
    pub const LANE_POSITION: u8 = 0x56;
    /// CO2 emission, mg/s over the last step (double).
    pub const CO2_EMISSION: u8 = 0x60;
    /// Fuel consumption, mg/s (double).
    pub const FUEL_CONSUMPTION: u8 = 0x65;
    /// Leader (parameterised: double look-ahead; compound of id and gap).
    pub const LEADER: u8 = 0x68;
    /// Electricity consumption, Wh/s over the last step (double).
    pub const ELECTRICITY_CONSUMPTION: u8 = 0x71;
    /// Acceleration in the last step, m/s² (double); as a set command a compound of accel and duration.
    pub const ACCELERATION: u8 = 0x72;
    /// Speed SUMO's own model would drive (double).
    pub const SPEED_WITHOUT_TRACI: u8 = 0xb1;
    /// Speed mode (int bit set; 32 = every check off).
    pub const SPEED_MODE: u8 = 0xb3;
    /// Lane-change mode (int; 0 = none).
    pub const LANE_CHANGE_MODE: u8 = 0xb6;
}

/// Simulation variables (get 0xab / subscription 0xdb).
pub mod simulation {
    /// Collision details of the last step (compound).
    pub const COLLISIONS: u8 = 0x23;
    /// Current simulation time, s (double): the end of the last step.
    pub const TIME: u8 = 0x66;
    /// Vehicles loaded in the last step (stringList).
    pub const LOADED_IDS: u8 = 0x72;
    /// Vehicles departed in the last step (stringList).
    pub const DEPARTED_IDS: u8 = 0x74;
    /// Vehicles that started teleporting in the last step (stringList).
    pub const STARTING_TELEPORT_IDS: u8 = 0x76;
    /// Vehicles arrived in the last step (stringList).
    pub const ARRIVED_IDS: u8 = 0x7a;
    /// Step length, s (double).
    pub const DELTA_T: u8 = 0x7b;
    /// Vehicles still expected: in the network plus waiting to be inserted (int).
    pub const MIN_EXPECTED_NUMBER: u8 = 0x7d;
    /// Number of vehicles involved in a collision that started in the last step (int).
    pub const COLLIDING_VEHICLES_NUMBER: u8 = 0x80;
    /// Vehicles involved in a collision that started in the last step (stringList).
    pub const COLLIDING_VEHICLES_IDS: u8 = 0x81;
    /// Vehicles that performed an emergency stop in the last step (stringList).
    pub const EMERGENCYSTOPPING_VEHICLES_IDS: u8 = 0x8a;
}

/// Domain ids of context subscriptions (the get-command id of the objects reported).
pub mod domain {
    /// Vehicles.
    pub const VEHICLE: u8 = 0xa4;
}

/// Type ids of typed values.
pub mod types {
    /// 2D position: two doubles.
    pub const POSITION_2D: u8 = 0x01;
    /// 3D position: three doubles.
    pub const POSITION_3D: u8 = 0x03;
    /// Road-map position: string edge, double position, ubyte lane.
    pub const POSITION_ROADMAP: u8 = 0x04;
    /// Polygon: ubyte n (0 means an int n follows), then n × (double, double).
    pub const POLYGON: u8 = 0x06;
    /// Unsigned byte.
    pub const UBYTE: u8 = 0x07;
    /// Signed byte.
    pub const BYTE: u8 = 0x08;
    /// 32-bit integer.
    pub const INTEGER: u8 = 0x09;
    /// 64-bit double.
    pub const DOUBLE: u8 = 0x0B;
    /// String: int length, bytes.
    pub const STRING: u8 = 0x0C;
    /// String list: int n, n strings.
    pub const STRING_LIST: u8 = 0x0E;
    /// Compound: int n, n typed values.
    pub const COMPOUND: u8 = 0x0F;
    /// Double list: int n, n doubles.
    pub const DOUBLE_LIST: u8 = 0x10;
    /// Colour: four ubytes (RGBA).
    pub const COLOR: u8 = 0x11;
}

/// Status result bytes.
pub mod status {
    /// Success.
    pub const OK: u8 = 0x00;
    /// Not implemented.
    pub const NOT_IMPLEMENTED: u8 = 0x01;
    /// Error.
    pub const ERROR: u8 = 0xFF;
}

/// SUMO's "invalid" double; as a subscription's begin and end it means "from now on, for ever".
pub const INVALID_DOUBLE: f64 = -1_073_741_824.0;

/// Speed mode with every check off: setSpeed is obeyed exactly.
pub const SPEED_MODE_ALL_CHECKS_OFF: i32 = 32;
/// SUMO's default speed mode.
pub const SPEED_MODE_DEFAULT: i32 = 31;
