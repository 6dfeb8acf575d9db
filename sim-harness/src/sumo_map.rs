//! The intersection map from SUMO's own network: `netconvert` turns a scenario's plain-XML sources
//! (`scenarios/<name>/<name>.nod.xml` and `.edg.xml`) into a `net.xml`, and the lane shapes of that network
//! become the centre-lines that [`MapBuilder`] turns into an [`IntersectionMap`].
//!
//! Scenario conventions (see `scenarios/README.md`): centre node `C`; arms `S`, `E`, `N`, `W` with approach
//! edges `S2C`, `E2C`, `N2C`, `W2C` and exit edges `C2S`, `C2E`, `C2N`, `C2W`, one lane each. Arm index
//! 0 = south, 1 = east, 2 = north, 3 = west; path id = 3·approach + turn (0 = right, 1 = straight, 2 = left);
//! exit arm = (approach + 1 + turn) mod 4, exactly as [`IntersectionMap::paper`] numbers them.
//!
//! A movement's centre-line is the approach lane's shape, the shapes of the internal lanes `:C_*` that the
//! `<connection>` elements lead through (a left turn on a priority junction passes two: the second behind an
//! internal junction), then the exit lane's shape. Its stop line is the approach lane's last point and its
//! junction exit the exit lane's first point. Coordinates are taken relative to the centre junction.

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use rsu_runtime::map::{IntersectionMap, MAX_POLYLINE_POINTS, MapBuilder, MapError, PathGeometry, Turn};

/// Arm letters in arm-index order (0 = south, 1 = east, 2 = north, 3 = west).
pub const ARMS: [char; 4] = ['S', 'E', 'N', 'W'];
/// Id of the centre junction.
pub const CENTRE: &str = "C";
/// The SUMO release the scenarios and committed networks are built with.
pub const SUMO_VERSION: &str = "1.28.0";
/// How to install [`SUMO_VERSION`] into the project's virtual environment.
pub use sumo_traci::INSTALL_HINT;

/// `netconvert` options besides the inputs and the output. Defaults that shape the geometry are pinned so that
/// a change of SUMO's defaults shows up as a changed network rather than silently.
pub const NETCONVERT_OPTIONS: &[&str] = &[
    "--no-turnarounds",
    "true",
    "--offset.disable-normalization",
    "true",
    "--default.lanewidth",
    "3.2",
    "--default.junctions.radius",
    "4",
    "--junctions.corner-detail",
    "5",
    "--junctions.internal-link-detail",
    "5",
    "--precision",
    "2",
];

/// Consecutive lane shapes closer than this are taken to meet in one point, m.
const JOIN_TOLERANCE_M: f64 = 1e-3;
/// Largest gap allowed between the end of one lane and the start of the next, m (SUMO writes 0.01 m coordinates).
const MAX_GAP_M: f64 = 0.05;
/// Largest difference between a lane's `length` attribute and the length of its shape, m. Vehicles' lane
/// positions in SUMO are measured in `length`, the map's in shape length: they must agree.
const MAX_LENGTH_MISMATCH_M: f64 = 0.1;

/// A built-in scenario.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scenario {
    /// The paper's junction: 100 m approaches, 50 m exits, 13.89 m/s.
    Paper,
    /// The reference code's junction: 50 m arms, 30 m/s, centre radius 7.44 m.
    Reference,
}

impl Scenario {
    /// Both scenarios.
    pub const ALL: [Scenario; 2] = [Scenario::Paper, Scenario::Reference];

    /// Directory and file-name stem.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Paper => "paper",
            Scenario::Reference => "reference",
        }
    }

    /// The scenario's directory under a scenarios root.
    pub fn dir(self, scenarios: &Path) -> PathBuf {
        scenarios.join(self.name())
    }

    /// Plain-XML node file.
    pub fn nodes(self, scenarios: &Path) -> PathBuf {
        self.dir(scenarios).join(format!("{}.nod.xml", self.name()))
    }

    /// Plain-XML edge file.
    pub fn edges(self, scenarios: &Path) -> PathBuf {
        self.dir(scenarios).join(format!("{}.edg.xml", self.name()))
    }

    /// The committed network.
    pub fn net(self, scenarios: &Path) -> PathBuf {
        self.dir(scenarios).join(format!("{}.net.xml", self.name()))
    }

    /// The committed postcard map.
    pub fn map(self, scenarios: &Path) -> PathBuf {
        self.dir(scenarios).join("map.postcard")
    }
}

/// The scenarios directory of this crate's source tree.
pub fn default_scenarios_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios"))
}

/// Why a map could not be made from SUMO.
#[derive(Debug)]
pub enum SumoMapError {
    /// No `netconvert` executable in any of the places looked at.
    NetconvertNotFound {
        /// Every candidate path tried, in order.
        looked: Vec<PathBuf>,
    },
    /// `netconvert` could not be started or failed.
    Netconvert {
        /// The executable.
        program: PathBuf,
        /// What went wrong (exit status and its stderr, or the start error).
        message: String,
    },
    /// Reading or writing a file failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The file is not well-formed XML.
    Xml {
        /// The file.
        path: PathBuf,
        /// Parser message.
        message: String,
    },
    /// The network lacks an element or attribute the map needs, or has an unusable one.
    Net {
        /// The file.
        path: PathBuf,
        /// What is missing or wrong.
        message: String,
    },
    /// The centre-lines did not make a valid map.
    Map {
        /// The file.
        path: PathBuf,
        /// The builder's reason.
        error: MapError,
    },
}

impl core::fmt::Display for SumoMapError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SumoMapError::NetconvertNotFound { looked } => {
                write!(f, "netconvert not found; looked at ")?;
                if looked.is_empty() {
                    write!(f, "nothing (no SUMO_HOME, no virtual environment, empty PATH)")?;
                }
                for (i, p) in looked.iter().enumerate() {
                    write!(f, "{}{}", if i == 0 { "" } else { ", " }, p.display())?;
                }
                write!(f, "; {INSTALL_HINT}")
            }
            SumoMapError::Netconvert { program, message } => write!(f, "{}: {message}", program.display()),
            SumoMapError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            SumoMapError::Xml { path, message } => write!(f, "{}: not well-formed XML: {message}", path.display()),
            SumoMapError::Net { path, message } => write!(f, "{}: {message}", path.display()),
            SumoMapError::Map { path, error } => write!(f, "{}: invalid map: {error}", path.display()),
        }
    }
}

impl std::error::Error for SumoMapError {}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SumoMapError + '_ {
    move |source| SumoMapError::Io { path: path.to_path_buf(), source }
}

/// File name of the executable on this platform.
fn netconvert_name() -> String {
    format!("netconvert{}", std::env::consts::EXE_SUFFIX)
}

/// Where SUMO's tools are looked for (`$SUMO_HOME/bin`, virtual environments, `PATH`): the `sumo` lookup's
/// order, shared by the `netconvert` one.
pub use sumo_traci::ToolSearch;

/// Finds `netconvert` (see [`ToolSearch`] for where).
pub fn locate_netconvert() -> Result<PathBuf, SumoMapError> {
    let search = ToolSearch::from_env();
    locate_netconvert_in(search.sumo_home.as_deref(), &search.venvs, search.path_var.as_deref())
}

/// [`locate_netconvert`] with the environment given explicitly.
pub fn locate_netconvert_in(
    sumo_home: Option<&Path>,
    venvs: &[PathBuf],
    path_var: Option<&OsStr>,
) -> Result<PathBuf, SumoMapError> {
    let name = netconvert_name();
    let mut looked: Vec<PathBuf> = Vec::new();
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(home) = sumo_home {
        candidates.push(home.join("bin").join(&name));
    }
    candidates.extend(venvs.iter().map(|v| v.join("bin").join(&name)));
    if let Some(path) = path_var {
        candidates.extend(std::env::split_paths(path).filter(|d| !d.as_os_str().is_empty()).map(|d| d.join(&name)));
    }
    for candidate in candidates {
        if looked.contains(&candidate) {
            continue;
        }
        if candidate.is_file() {
            return Ok(candidate);
        }
        looked.push(candidate);
    }
    Err(SumoMapError::NetconvertNotFound { looked })
}

/// The first line of `netconvert --version`, e.g. `Eclipse SUMO netconvert 1.28.0`.
pub fn netconvert_version(netconvert: &Path) -> Result<String, SumoMapError> {
    let output = Command::new(netconvert).arg("--version").output().map_err(|e| SumoMapError::Netconvert {
        program: netconvert.to_path_buf(),
        message: format!("cannot run: {e}"),
    })?;
    let text = String::from_utf8_lossy(&output.stdout);
    match text.lines().next() {
        Some(line) if output.status.success() && !line.trim().is_empty() => Ok(line.trim().to_string()),
        _ => Err(SumoMapError::Netconvert {
            program: netconvert.to_path_buf(),
            message: format!("`--version` failed ({})", output.status),
        }),
    }
}

/// Runs `netconvert` on plain-XML nodes and edges and writes the network to `out`. The header comment that
/// `netconvert` writes (a time stamp and the absolute input paths) is replaced by a fixed one, so that the
/// same inputs and SUMO version give the same bytes.
pub fn run_netconvert(netconvert: &Path, nodes: &Path, edges: &Path, out: &Path) -> Result<(), SumoMapError> {
    for input in [nodes, edges] {
        if !input.is_file() {
            return Err(SumoMapError::Io {
                path: input.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "input file not found"),
            });
        }
    }
    let version = netconvert_version(netconvert)?;
    let work = TempDir::new()?;
    let raw = work.path().join("net.xml");
    let mut command = Command::new(netconvert);
    command.arg("--node-files").arg(nodes).arg("--edge-files").arg(edges).arg("--output-file").arg(&raw);
    command.args(NETCONVERT_OPTIONS);
    if std::env::var_os("SUMO_HOME").is_none() {
        if let Some(home) = sumo_traci::launch::home_of(netconvert) {
            command.env("SUMO_HOME", home);
        } else if !sumo_traci::launch::is_script(netconvert) {
            // Without SUMO_HOME the schemas would be fetched from the web; skip validation instead. (A virtual
            // environment's `netconvert` is a Python wrapper that sets SUMO_HOME itself.)
            command.args(["--xml-validation", "never"]);
        }
    }
    let output = command.output().map_err(|e| SumoMapError::Netconvert {
        program: netconvert.to_path_buf(),
        message: format!("cannot run: {e}"),
    })?;
    if !output.status.success() {
        return Err(SumoMapError::Netconvert {
            program: netconvert.to_path_buf(),
            message: format!(
                "failed ({}) on {} and {}:\n{}",
                output.status,
                nodes.display(),
                edges.display(),
                String::from_utf8_lossy(&output.stderr).trim()
            ),
        });
    }
    let text = std::fs::read_to_string(&raw).map_err(io_error(&raw))?;
    let header = format!(
        "<!-- generated by sim-harness from {} and {} with {version}, options: {} -->",
        file_name(nodes),
        file_name(edges),
        // `--` may not appear in an XML comment: write the options as name=value.
        NETCONVERT_OPTIONS
            .chunks(2)
            .map(|o| format!("{}={}", o[0].trim_start_matches('-'), o[1]))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let text = replace_generated_comment(&text, &header);
    rsu_runtime::onnx::write_atomically(out, text.as_bytes()).map_err(io_error(out))
}

fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string())
}

/// Replaces the first `<!-- generated on … -->` comment by `header`; leaves the text as it is without one.
fn replace_generated_comment(text: &str, header: &str) -> String {
    let Some(start) = text.find("<!-- generated on") else { return text.to_string() };
    let Some(len) = text[start..].find("-->") else { return text.to_string() };
    format!("{}{}{}", &text[..start], header, &text[start + len + 3..])
}

/// A map made from a SUMO network, with the centre-lines it was built from.
#[derive(Debug)]
pub struct SumoMap {
    /// The validated map.
    pub map: IntersectionMap,
    /// Centre-lines in path-id order.
    pub paths: Vec<PathGeometry>,
    /// Lane ids each path runs along (approach, internal lanes, exit), in path-id order.
    pub lanes: Vec<Vec<String>>,
}

impl SumoMap {
    /// The map's postcard bytes.
    pub fn to_postcard(&self) -> Result<Vec<u8>, MapError> {
        let mut buf = vec![0u8; 16 * 1024];
        let len = self.map.to_postcard(&mut buf)?.len();
        buf.truncate(len);
        Ok(buf)
    }
}

/// Runs `netconvert` on a scenario's plain XML, writes the network to `net_out` and builds the map from it.
pub fn build_scenario(
    netconvert: &Path,
    scenarios: &Path,
    scenario: Scenario,
    net_out: &Path,
) -> Result<SumoMap, SumoMapError> {
    run_netconvert(netconvert, &scenario.nodes(scenarios), &scenario.edges(scenarios), net_out)?;
    map_from_net_file(net_out)
}

/// Builds the map from a `net.xml` file.
pub fn map_from_net_file(path: &Path) -> Result<SumoMap, SumoMapError> {
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    map_from_net_str(&text, path)
}

struct Lane {
    edge: String,
    index: u32,
    length_m: f64,
    speed_mps: f64,
    shape: Vec<[f64; 2]>,
}

struct Connection {
    from: String,
    to: String,
    from_lane: u32,
    via: Option<String>,
    dir: Option<String>,
}

struct Net {
    lanes: BTreeMap<String, Lane>,
    /// Lane ids of each normal (non-internal) edge, in index order.
    edges: BTreeMap<String, Vec<String>>,
    connections: Vec<Connection>,
    centre: [f64; 2],
}

/// Builds the map from `net.xml` text; `path` only names the file in errors.
pub fn map_from_net_str(text: &str, path: &Path) -> Result<SumoMap, SumoMapError> {
    let net_error = |message: String| SumoMapError::Net { path: path.to_path_buf(), message };
    let net = parse_net(text, path)?;
    let mut builder = MapBuilder::new();
    let mut paths = Vec::new();
    let mut lanes = Vec::new();
    for (approach, arm) in ARMS.iter().enumerate() {
        for (t, turn) in [Turn::Right, Turn::Straight, Turn::Left].into_iter().enumerate() {
            let exit = (approach + 1 + t) % 4;
            let (geometry, lane_ids) = movement(&net, approach as u8, exit as u8, turn).map_err(&net_error)?;
            let id =
                builder.add_path(geometry.clone()).map_err(|error| SumoMapError::Map { path: path.into(), error })?;
            if id as usize != 3 * approach + t {
                return Err(net_error(format!(
                    "movement from arm {arm} got path id {id}, expected {}",
                    3 * approach + t
                )));
            }
            paths.push(geometry);
            lanes.push(lane_ids);
        }
    }
    let speed = speed_limit(&net).map_err(&net_error)?;
    let map = builder.build(speed as f32).map_err(|error| SumoMapError::Map { path: path.to_path_buf(), error })?;
    Ok(SumoMap { map, paths, lanes })
}

fn parse_net(text: &str, path: &Path) -> Result<Net, SumoMapError> {
    let doc = roxmltree::Document::parse(text)
        .map_err(|e| SumoMapError::Xml { path: path.to_path_buf(), message: e.to_string() })?;
    let net_error = |message: String| SumoMapError::Net { path: path.to_path_buf(), message };
    let root = doc.root_element();
    if root.tag_name().name() != "net" {
        return Err(net_error(format!("root element is <{}>, expected <net>", root.tag_name().name())));
    }
    let mut net = Net { lanes: BTreeMap::new(), edges: BTreeMap::new(), connections: Vec::new(), centre: [0.0; 2] };
    let mut centre = None;
    for node in root.children().filter(|n| n.is_element()) {
        match node.tag_name().name() {
            "edge" => {
                let edge_id = attr(&node, "id", "<edge>").map_err(&net_error)?;
                let internal = node.attribute("function") == Some("internal");
                let mut lane_ids = Vec::new();
                for lane in node.children().filter(|n| n.has_tag_name("lane")) {
                    let what = format!("<lane> of edge {edge_id}");
                    let id = attr(&lane, "id", &what).map_err(&net_error)?;
                    let what = format!("lane {id}");
                    let parsed = Lane {
                        edge: edge_id.to_string(),
                        index: number(&lane, "index", &what).map_err(&net_error)?,
                        length_m: number(&lane, "length", &what).map_err(&net_error)?,
                        speed_mps: number(&lane, "speed", &what).map_err(&net_error)?,
                        shape: shape(attr(&lane, "shape", &what).map_err(&net_error)?, &what).map_err(&net_error)?,
                    };
                    let shape_m = polyline_length(&parsed.shape);
                    if (shape_m - parsed.length_m).abs() > MAX_LENGTH_MISMATCH_M {
                        return Err(net_error(format!(
                            "lane {id}: length attribute {:.2} m but its shape is {shape_m:.2} m long, so SUMO's lane \
                             positions would not match the map (give no explicit edge lengths)",
                            parsed.length_m
                        )));
                    }
                    lane_ids.push((parsed.index, id.to_string()));
                    net.lanes.insert(id.to_string(), parsed);
                }
                if !internal {
                    lane_ids.sort();
                    net.edges.insert(edge_id.to_string(), lane_ids.into_iter().map(|(_, id)| id).collect());
                }
            }
            "connection" => {
                let what = "<connection>";
                net.connections.push(Connection {
                    from: attr(&node, "from", what).map_err(&net_error)?.to_string(),
                    to: attr(&node, "to", what).map_err(&net_error)?.to_string(),
                    from_lane: number(&node, "fromLane", what).map_err(&net_error)?,
                    via: node.attribute("via").map(str::to_string),
                    dir: node.attribute("dir").map(str::to_string),
                });
            }
            "junction" if node.attribute("id") == Some(CENTRE) => {
                let what = format!("junction {CENTRE}");
                centre = Some([
                    number(&node, "x", &what).map_err(&net_error)?,
                    number(&node, "y", &what).map_err(&net_error)?,
                ]);
            }
            _ => {}
        }
    }
    net.centre = centre.ok_or_else(|| net_error(format!("no <junction id=\"{CENTRE}\"> (the centre node)")))?;
    Ok(net)
}

fn attr<'a>(node: &roxmltree::Node<'a, '_>, name: &str, what: &str) -> Result<&'a str, String> {
    node.attribute(name).ok_or_else(|| format!("{what} has no `{name}` attribute"))
}

fn number<T: std::str::FromStr>(node: &roxmltree::Node<'_, '_>, name: &str, what: &str) -> Result<T, String> {
    let text = attr(node, name, what)?;
    text.trim().parse().map_err(|_| format!("{what}: `{name}` is not a number: {text:?}"))
}

fn shape(text: &str, what: &str) -> Result<Vec<[f64; 2]>, String> {
    let mut points = Vec::new();
    for pair in text.split_whitespace() {
        let mut coords = pair.split(',').map(|c| c.parse::<f64>());
        match (coords.next(), coords.next()) {
            (Some(Ok(x)), Some(Ok(y))) if x.is_finite() && y.is_finite() => points.push([x, y]),
            _ => return Err(format!("{what}: bad shape point {pair:?}")),
        }
    }
    if points.len() < 2 {
        return Err(format!("{what}: shape has fewer than two points"));
    }
    Ok(points)
}

fn polyline_length(points: &[[f64; 2]]) -> f64 {
    points.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum()
}

/// The single lane of a normal edge.
fn only_lane<'a>(net: &'a Net, edge: &str) -> Result<&'a str, String> {
    match net.edges.get(edge).map(Vec::as_slice) {
        None => Err(format!("no edge {edge}")),
        Some([lane]) => Ok(lane),
        Some(lanes) => Err(format!("edge {edge} has {} lanes, the map supports one", lanes.len())),
    }
}

fn movement(net: &Net, approach: u8, exit: u8, turn: Turn) -> Result<(PathGeometry, Vec<String>), String> {
    let from = format!("{}2{CENTRE}", ARMS[approach as usize]);
    let to = format!("{CENTRE}2{}", ARMS[exit as usize]);
    let approach_lane = only_lane(net, &from)?;
    let exit_lane = only_lane(net, &to)?;
    let expected_dir = match turn {
        Turn::Right => "r",
        Turn::Straight => "s",
        Turn::Left => "l",
    };
    let first = net
        .connections
        .iter()
        .find(|c| c.from == from && c.to == to && c.from_lane == 0)
        .ok_or_else(|| format!("no <connection from=\"{from}\" to=\"{to}\"> ({turn:?} turn)"))?;
    if let Some(dir) = &first.dir
        && dir != expected_dir
    {
        return Err(format!(
            "<connection from=\"{from}\" to=\"{to}\"> has dir=\"{dir}\", expected \"{expected_dir}\" ({turn:?} turn): \
             the arms are not where the scenario conventions put them"
        ));
    }
    let mut lane_ids = vec![approach_lane.to_string()];
    let mut via = first.via.clone().ok_or_else(|| {
        format!("<connection from=\"{from}\" to=\"{to}\"> has no via (the net has no internal lanes)")
    })?;
    loop {
        if lane_ids.len() > 8 {
            return Err(format!("internal lanes from {from} to {to} do not end (via chain {lane_ids:?})"));
        }
        let lane =
            net.lanes.get(&via).ok_or_else(|| format!("no <lane id=\"{via}\"> (via of a connection to {to})"))?;
        lane_ids.push(via.clone());
        let next = net
            .connections
            .iter()
            .find(|c| c.from == lane.edge && c.from_lane == lane.index && c.to == to)
            .ok_or_else(|| format!("no <connection from=\"{}\" to=\"{to}\"> after internal lane {via}", lane.edge))?;
        match &next.via {
            Some(v) => via = v.clone(),
            None => break,
        }
    }
    lane_ids.push(exit_lane.to_string());

    let mut points: heapless::Vec<[f32; 2], MAX_POLYLINE_POINTS> = heapless::Vec::new();
    let mut last: Option<[f64; 2]> = None;
    let (mut entry_point, mut exit_point) = (0, 0);
    for (k, id) in lane_ids.iter().enumerate() {
        let lane = net.lanes.get(id).ok_or_else(|| format!("no <lane id=\"{id}\">"))?;
        for (i, p) in lane.shape.iter().enumerate() {
            let p = [p[0] - net.centre[0], p[1] - net.centre[1]];
            let joins = last.map(|q| (p[0] - q[0]).hypot(p[1] - q[1]));
            if i == 0
                && let Some(gap) = joins
                && gap > MAX_GAP_M
            {
                return Err(format!("lane {id} starts {gap:.2} m away from the end of lane {}", lane_ids[k - 1]));
            }
            if joins.is_none_or(|d| d > JOIN_TOLERANCE_M) {
                points
                    .push([p[0] as f32, p[1] as f32])
                    .map_err(|_| format!("path {from}->{to} has more than {MAX_POLYLINE_POINTS} points"))?;
                last = Some(p);
            }
            if k == lane_ids.len() - 1 && i == 0 {
                exit_point = points.len() - 1;
            }
        }
        if k == 0 {
            entry_point = points.len() - 1;
        }
    }
    Ok((PathGeometry { approach, exit, turn, points, entry_point, exit_point }, lane_ids))
}

/// The speed limit: the speed of the (equal) normal lanes.
fn speed_limit(net: &Net) -> Result<f64, String> {
    let mut speeds = net.edges.values().flatten().filter_map(|id| net.lanes.get(id).map(|l| (id, l.speed_mps)));
    let (first_id, speed) = speeds.next().ok_or("no normal edges")?;
    for (id, s) in speeds {
        if (s - speed).abs() > 1e-6 {
            return Err(format!("lane {id} has speed {s} m/s but lane {first_id} has {speed} m/s; the map needs one"));
        }
    }
    Ok(speed)
}

/// A directory removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<Self, SumoMapError> {
        use std::sync::atomic::{AtomicU32, Ordering};
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let nanos =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let name = format!(
            "sim-harness-netconvert-{}-{}-{nanos}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let dir = std::env::temp_dir().join(name);
        std::fs::create_dir_all(&dir).map_err(io_error(&dir))?;
        Ok(Self(dir))
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_comment_is_replaced() {
        let text = "<?xml?>\n\n<!-- generated on 2026 by x\n<cfg/>\n-->\n\n<net/>";
        assert_eq!(replace_generated_comment(text, "<!-- h -->"), "<?xml?>\n\n<!-- h -->\n\n<net/>");
        assert_eq!(replace_generated_comment("<net/>", "<!-- h -->"), "<net/>");
    }

    #[test]
    fn shapes_parse_and_reject_garbage() {
        assert_eq!(shape("1.00,2.00 3,4", "l").unwrap(), vec![[1.0, 2.0], [3.0, 4.0]]);
        assert!(shape("1.00,2.00", "l").unwrap_err().contains("fewer than two"));
        assert!(shape("1.00,x 3,4", "l").unwrap_err().contains("bad shape point"));
    }
}
