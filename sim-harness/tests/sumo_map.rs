//! The map made from SUMO's network (netconvert 1.28.0 on `scenarios/<name>/*.xml`) against the built-in
//! analytic maps, the committed outputs, and the error paths.
//!
//! These tests need `netconvert` (CI installs `eclipse-sumo==1.28.0` into `.venv`); without it they fail and
//! say where they looked.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use rsu_runtime::map::{ConflictKind, IntersectionMap};
use sim_harness::sumo_map::{
    self, Scenario, SumoMap, SumoMapError, locate_netconvert_in, map_from_net_file, map_from_net_str,
};

/// Largest allowed difference between the SUMO-derived and the built-in positions, m.
///
/// Straight lanes agree exactly: both put the junction border 7.2 m (paper) or 10.64 m (reference) from the
/// centre and the lanes 1.6 m right of the arm axis, so every entry position and every straight path's exit
/// and length match to 1e-4 m. What differs is the shape of the turns: SUMO's are Bézier curves sampled at
/// 5 points, the built-in's circular arcs. On the paper junction the turns are 0.23 m (right) and 0.38 m
/// (left) longer in SUMO and the crossing points move by up to 0.55 m; 1 m (a fifth of a car length) bounds
/// that with margin. On the reference junction, 1.5 times as large, the turns are 0.39 m and 0.52 m longer and
/// the straight-against-left crossings move by 1.03 m along the straight path: it gets 1.5 m. The RSU uses the
/// SUMO-derived `map.postcard` where it matters; the built-in maps only have to be close.
fn tolerance_m(scenario: Scenario) -> f32 {
    match scenario {
        Scenario::Paper => 1.0,
        Scenario::Reference => 1.5,
    }
}

fn netconvert() -> PathBuf {
    match sumo_map::locate_netconvert() {
        Ok(path) => path,
        Err(e) => panic!("these tests need SUMO's netconvert: {e}"),
    }
}

/// A fresh temporary directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("sim-harness-sumo-map-test-{}-{n}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The scenario's map built now, and the text of the network netconvert wrote for it.
fn fresh(scenario: Scenario) -> (SumoMap, String) {
    let dir = Scratch::new(scenario.name());
    let net = dir.join(&format!("{}.net.xml", scenario.name()));
    let built = sumo_map::build_scenario(&netconvert(), &sumo_map::default_scenarios_dir(), scenario, &net)
        .unwrap_or_else(|e| panic!("{e}"));
    let text = std::fs::read_to_string(&net).unwrap();
    (built, text)
}

fn builtin(scenario: Scenario) -> IntersectionMap {
    match scenario {
        Scenario::Paper => IntersectionMap::paper(),
        Scenario::Reference => IntersectionMap::reference(),
    }
}

type Pairs = BTreeMap<(u8, u8), (ConflictKind, f32, f32)>;

fn pairs(map: &IntersectionMap) -> Pairs {
    map.conflicts().iter().map(|c| ((c.path_a, c.path_b), (c.kind, c.s_a_m, c.s_b_m))).collect()
}

#[test]
fn sumo_maps_have_the_built_in_paths_and_conflict_pairs() {
    for scenario in Scenario::ALL {
        let (sumo, _) = fresh(scenario);
        let (sumo, ours) = (&sumo.map, builtin(scenario));
        assert_eq!(sumo.path_count(), 12, "{scenario:?}");
        assert_eq!(sumo.speed_limit_mps(), ours.speed_limit_mps(), "{scenario:?}");
        for id in 0..12u8 {
            let (a, b) = (sumo.path(id).unwrap(), ours.path(id).unwrap());
            assert_eq!((a.approach, a.exit, a.turn), (b.approach, b.exit, b.turn), "{scenario:?} path {id}");
        }
        let kinds = |m: &IntersectionMap| pairs(m).into_iter().map(|(k, v)| (k, v.0)).collect::<Vec<_>>();
        assert_eq!(kinds(sumo), kinds(&ours), "{scenario:?}: conflicting pairs and kinds");
        assert_eq!(sumo.conflicts().len(), 28, "{scenario:?}");
        // Opposite left turns pass each other in SUMO's geometry too.
        assert!(sumo.conflict(2, 8).is_none() && sumo.conflict(5, 11).is_none(), "{scenario:?}");
        // The crossing angles, which size the shield's conflict zones, agree within 20°
        // (SUMO's left-turn curves are flatter polylines than our arcs: up to 17° apart on the reference map).
        for (c, d) in sumo.conflicts().iter().zip(ours.conflicts()) {
            let (s, b) = (c.angle_rad.to_degrees(), d.angle_rad.to_degrees());
            assert!((s - b).abs() < 20.0, "{scenario:?} {} x {}: SUMO {s:.1}°, built-in {b:.1}°", c.path_a, c.path_b);
        }
    }
}

#[test]
fn sumo_positions_agree_with_the_built_in_maps() {
    for scenario in Scenario::ALL {
        let (sumo, _) = fresh(scenario);
        let (sumo, ours) = (&sumo.map, builtin(scenario));
        let mut worst = (0.0f32, String::new());
        let mut failures = Vec::new();
        let tolerance = tolerance_m(scenario);
        let mut check = |what: String, s: f32, b: f32| {
            if (s - b).abs() > worst.0 {
                worst = ((s - b).abs(), what.clone());
            }
            if (s - b).abs() > tolerance {
                failures.push(format!("{what}: SUMO {s:.3} m, built-in {b:.3} m"));
            }
        };
        for id in 0..12u8 {
            let (a, b) = (sumo.path(id).unwrap(), ours.path(id).unwrap());
            check(format!("path {id} entry"), a.entry_m, b.entry_m);
            check(format!("path {id} exit"), a.exit_m, b.exit_m);
            check(format!("path {id} length"), a.length_m, b.length_m);
        }
        let ours = pairs(&ours);
        for ((a, b), (_, s_a, s_b)) in pairs(sumo) {
            let (_, o_a, o_b) = ours[&(a, b)];
            check(format!("conflict {a}x{b} s_a"), s_a, o_a);
            check(format!("conflict {a}x{b} s_b"), s_b, o_b);
        }
        eprintln!("{scenario:?}: largest difference {:.3} m ({})", worst.0, worst.1);
        assert!(
            failures.is_empty(),
            "{scenario:?}: positions off by more than {tolerance} m:\n{}",
            failures.join("\n")
        );
    }
}

#[test]
fn sumo_lanes_are_where_the_conventions_put_them() {
    let (paper, _) = fresh(Scenario::Paper);
    // South→north straight: S2C_0 from (1.6, −107.2) to the stop line (1.6, −7.2), the junction to (1.6, 7.2).
    let straight = &paper.paths[1];
    assert_eq!(paper.lanes[1], ["S2C_0", ":C_7_0", "C2N_0"]);
    assert_eq!(straight.points[0], [1.6, -107.2]);
    assert_eq!(straight.points[straight.entry_point], [1.6, -7.2]);
    assert_eq!(straight.points[straight.exit_point], [1.6, 7.2]);
    // Left turns on the priority junction pass two internal lanes (an internal junction in between).
    for left in [2, 5, 8, 11] {
        let internal = paper.lanes[left].iter().filter(|l| l.starts_with(":C_")).count();
        let expected = if left == 2 || left == 8 { 2 } else { 1 };
        assert_eq!(internal, expected, "path {left}: {:?}", paper.lanes[left]);
    }
}

#[test]
fn committed_outputs_equal_fresh_ones() {
    let scenarios = sumo_map::default_scenarios_dir();
    for scenario in Scenario::ALL {
        let (built, net) = fresh(scenario);
        let committed_map = scenario.map(&scenarios);
        let committed = std::fs::read(&committed_map).unwrap_or_else(|e| panic!("{}: {e}", committed_map.display()));
        assert!(
            committed == built.to_postcard().unwrap(),
            "{} is stale: regenerate with `cargo run -p sim-harness -- map --scenario {}`",
            committed_map.display(),
            scenario.name()
        );
        let from_postcard = IntersectionMap::from_postcard(&committed).unwrap();
        assert_eq!(from_postcard.repr(), built.map.repr());
        let committed_net = scenario.net(&scenarios);
        let text =
            std::fs::read_to_string(&committed_net).unwrap_or_else(|e| panic!("{}: {e}", committed_net.display()));
        assert!(
            text == net,
            "{} differs from netconvert's output (another SUMO version?): regenerate with \
             `cargo run -p sim-harness -- map --scenario {}`",
            committed_net.display(),
            scenario.name()
        );
        // The committed network alone gives the same map (no SUMO needed on the RSU side).
        assert_eq!(map_from_net_file(&committed_net).unwrap().map.repr(), built.map.repr());
    }
}

#[test]
fn netconvert_output_is_deterministic() {
    let (first, text) = fresh(Scenario::Paper);
    let (second, again) = fresh(Scenario::Paper);
    assert_eq!(text, again);
    assert_eq!(first.to_postcard().unwrap(), second.to_postcard().unwrap());
    assert!(text.contains("generated by sim-harness") && !text.contains("generated on"));
}

#[test]
fn corrupt_networks_give_errors_naming_the_file_and_the_element() {
    let path = Path::new("broken.net.xml");
    let (_, good) = fresh(Scenario::Paper);

    let err = map_from_net_str(&good[..good.len() / 2], path).unwrap_err();
    assert!(matches!(err, SumoMapError::Xml { .. }), "{err}");
    assert!(err.to_string().starts_with("broken.net.xml: not well-formed XML"), "{err}");

    let err = map_from_net_str("<nodes/>", path).unwrap_err();
    assert!(err.to_string().contains("expected <net>"), "{err}");

    let no_exit = good.replace("<edge id=\"C2E\"", "<edge id=\"C2X\"");
    let err = map_from_net_str(&no_exit, path).unwrap_err();
    assert_eq!(err.to_string(), "broken.net.xml: no edge C2E");

    let no_centre = good.replace("<junction id=\"C\"", "<junction id=\"Z\"");
    let err = map_from_net_str(&no_centre, path).unwrap_err();
    assert!(err.to_string().contains("no <junction id=\"C\">"), "{err}");

    let no_via = good.replace(" via=\":C_6_0\"", "");
    let err = map_from_net_str(&no_via, path).unwrap_err();
    assert!(err.to_string().contains("<connection from=\"S2C\" to=\"C2E\"> has no via"), "{err}");

    let no_internal = good.replace("<lane id=\":C_13_0\"", "<lane id=\":C_99_0\"");
    let err = map_from_net_str(&no_internal, path).unwrap_err();
    assert!(err.to_string().contains("no <lane id=\":C_13_0\">"), "{err}");

    let bad_shape = good.replace("shape=\"1.60,-107.20 1.60,-7.20\"", "shape=\"1.60,-107.20 1.60,oops\"");
    let err = map_from_net_str(&bad_shape, path).unwrap_err();
    assert!(err.to_string().contains("lane S2C_0: bad shape point \"1.60,oops\""), "{err}");

    let long = good.replace(
        "id=\"S2C_0\" index=\"0\" speed=\"13.89\" length=\"100.00\"",
        "id=\"S2C_0\" index=\"0\" speed=\"13.89\" length=\"150.00\"",
    );
    assert_ne!(long, good);
    let err = map_from_net_str(&long, path).unwrap_err();
    assert!(err.to_string().contains("lane S2C_0: length attribute 150.00 m but its shape is 100.00 m long"), "{err}");

    let swapped = good.replace(
        "<connection from=\"S2C\" to=\"C2E\" fromLane=\"0\" toLane=\"0\" via=\":C_6_0\" dir=\"r\"",
        "<connection from=\"S2C\" to=\"C2E\" fromLane=\"0\" toLane=\"0\" via=\":C_6_0\" dir=\"l\"",
    );
    assert_ne!(swapped, good);
    let err = map_from_net_str(&swapped, path).unwrap_err();
    assert!(err.to_string().contains("dir=\"l\", expected \"r\""), "{err}");

    let missing = Path::new("/nonexistent/paper.net.xml");
    let err = map_from_net_file(missing).unwrap_err();
    assert!(err.to_string().starts_with("/nonexistent/paper.net.xml: "), "{err}");

    // A map error (not a parse error) also names the file: the edges' speeds disagree.
    let slow = good.replacen("speed=\"13.89\" length=\"50.00\"", "speed=\"5.00\" length=\"50.00\"", 1);
    assert_ne!(slow, good);
    let err = map_from_net_str(&slow, path).unwrap_err();
    assert!(err.to_string().starts_with("broken.net.xml: lane ") && err.to_string().contains("speed"), "{err}");
}

#[test]
fn missing_netconvert_says_where_it_looked() {
    let empty = Scratch::new("empty");
    let venv = empty.join(".venv");
    let path_var = std::env::join_paths([empty.join("bin-a"), empty.join("bin-b")]).unwrap();
    let err =
        locate_netconvert_in(Some(&empty.join("sumo")), std::slice::from_ref(&venv), Some(&path_var)).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, SumoMapError::NetconvertNotFound { ref looked } if looked.len() == 4), "{text}");
    for dir in ["sumo/bin/netconvert", ".venv/bin/netconvert", "bin-a/netconvert", "bin-b/netconvert"] {
        assert!(text.contains(&empty.0.join(dir).display().to_string()), "{text} lacks {dir}");
    }
    assert!(text.contains("pip install eclipse-sumo==1.28.0"), "{text}");

    // SUMO_HOME first, then the virtual environment, then PATH.
    let home = Scratch::new("home");
    std::fs::create_dir_all(home.join("bin")).unwrap();
    std::fs::write(home.join("bin/netconvert"), "").unwrap();
    let found = home.join("bin/netconvert");
    assert_eq!(locate_netconvert_in(Some(&home.0), std::slice::from_ref(&venv), Some(&path_var)).unwrap(), found);
    assert_eq!(locate_netconvert_in(Some(&venv), std::slice::from_ref(&home.0), Some(&path_var)).unwrap(), found);
    let on_path = std::env::join_paths([empty.join("bin-a"), home.join("bin")]).unwrap();
    assert_eq!(locate_netconvert_in(None, &[], Some(&on_path)).unwrap(), found);

    // An executable that is not there is named in the error.
    let scenarios = sumo_map::default_scenarios_dir();
    let ghost = empty.join("no-such-netconvert");
    let err = sumo_map::build_scenario(&ghost, &scenarios, Scenario::Paper, &empty.join("x.net.xml")).unwrap_err();
    assert!(matches!(err, SumoMapError::Netconvert { .. }), "{err}");
    assert!(err.to_string().starts_with(&ghost.display().to_string()), "{err}");
}

#[test]
fn netconvert_failures_carry_its_message() {
    let dir = Scratch::new("bad-input");
    let nodes = dir.join("bad.nod.xml");
    let edges = dir.join("bad.edg.xml");
    std::fs::write(&nodes, "<nodes><node id=\"C\" x=\"0\" y=\"0\"/></nodes>").unwrap();
    std::fs::write(&edges, "<edges><edge id=\"X\" from=\"C\" to=\"nowhere\"/></edges>").unwrap();
    let err = sumo_map::run_netconvert(&netconvert(), &nodes, &edges, &dir.join("out.net.xml")).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, SumoMapError::Netconvert { .. }), "{text}");
    assert!(text.contains("bad.nod.xml") && text.contains("nowhere"), "{text}");

    let err = sumo_map::run_netconvert(&netconvert(), &dir.join("absent.nod.xml"), &edges, &dir.join("o.net.xml"))
        .unwrap_err();
    assert!(err.to_string().contains("absent.nod.xml: input file not found"), "{err}");
}
