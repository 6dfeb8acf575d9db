//! `plot-training` on small training logs written here as the Python trainer writes them: the plots exist,
//! parse as XML and hold one faint curve per seed plus the mean (and its band from two seeds on); bad logs are
//! refused with the file, line and column named.

mod common;

use std::path::{Path, PathBuf};

use common::harness;

use sim_harness::training::{Alignment, TrainingLog, default_grid, summarise};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rsu-training-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// A seed's log: extra columns around the four read, columns in a different order per seed.
fn seed_log(seed: u32, steps: &[u32]) -> String {
    let mut text = String::from("wall_s,front_size,step,actor_loss,collisions,hypervolume\n");
    for &s in steps {
        let hv = f64::from(s) / 100.0 + f64::from(seed);
        text += &format!("{},{},{s},{},{},{hv}\n", s / 10, 3 + seed, -0.5, seed % 2);
    }
    text
}

fn classes(svg: &str, class: &str) -> usize {
    let doc = roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed ({e}):\n{svg}"));
    doc.descendants().filter(|n| n.attribute("class").is_some_and(|c| c.split(' ').any(|w| w == class))).count()
}

fn legend_texts(svg: &str) -> String {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants()
        .filter(|n| n.attribute("class") == Some("legend"))
        .flat_map(|g| g.descendants().filter_map(|n| n.text().map(str::to_string)))
        .collect::<Vec<_>>()
        .join(" | ")
}

#[test]
fn three_seeds_give_curves_mean_and_band() {
    let d = dir("three");
    let logs: Vec<PathBuf> =
        (0..3).map(|k| write(&d, &format!("seed{k}.csv"), &seed_log(k, &[0, 1000, 2000, 3000]))).collect();
    let out = d.join("plots");
    let mut args = vec!["plot-training"];
    for l in &logs {
        args.extend(["--log", l.to_str().unwrap()]);
    }
    args.extend(["--out", out.to_str().unwrap()]);
    let (code, text) = harness(&args);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("seed2.csv: 4 evaluations, last at step 3000"), "{text}");
    for name in ["training_hypervolume.svg", "training_crashes.svg"] {
        let svg = std::fs::read_to_string(out.join(name)).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(classes(&svg, "run"), 3, "{name}");
        assert_eq!(classes(&svg, "summary"), 1, "{name}");
        assert_eq!(classes(&svg, "series"), 4, "{name}");
        assert_eq!(classes(&svg, "band"), 1, "{name}");
        let legend = legend_texts(&svg);
        assert!(legend.contains("3 seeds") && legend.contains("mean of 3 seeds"), "{legend}");
        assert!(legend.contains("95 % CI of mean, t(2 dof)"), "{legend}");
    }
    assert!(!out.read_dir().unwrap().any(|e| e.unwrap().file_name().to_string_lossy().contains(".tmp")));
}

#[test]
fn mean_and_band_are_those_of_the_seeds() {
    let d = dir("numbers");
    let logs: Vec<TrainingLog> =
        (0..3).map(|k| TrainingLog::read(&write(&d, &format!("s{k}.csv"), &seed_log(k, &[0, 500]))).unwrap()).collect();
    let s = summarise(&logs, |l| &l.hypervolume, Alignment::SharedSteps);
    assert_eq!(s.steps, [0.0, 500.0]);
    // Hypervolumes at step 500: 5, 6, 7: mean 6, s = 1, t(0.975, 2) = 4.3027.
    assert!((s.mean[1] - 6.0).abs() < 1e-12);
    assert!((s.half_width[1] - 4.3027 / 3f64.sqrt()).abs() < 1e-9, "{:?}", s.half_width);
    let one = summarise(&logs[..1], |l| &l.hypervolume, Alignment::SharedSteps);
    assert_eq!(one.mean, [0.0, 5.0]);
    assert!(one.half_width.is_empty());
}

#[test]
fn one_seed_has_no_band_and_says_so() {
    let d = dir("one");
    let log = write(&d, "only.csv", &seed_log(1, &[0, 10, 20]));
    let out = d.join("plots");
    let (code, err) = harness(&["plot-training", "--log", log.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let svg = std::fs::read_to_string(out.join("training_hypervolume.svg")).unwrap();
    assert_eq!(classes(&svg, "run"), 1);
    assert_eq!(classes(&svg, "summary"), 1);
    assert_eq!(classes(&svg, "band"), 0);
    assert!(legend_texts(&svg).contains("mean (1 seed: no band)"), "{}", legend_texts(&svg));
}

/// The trainer evaluates after the first episode past each multiple of 5 000 steps, so seeds rarely share a
/// step: each is interpolated onto a common grid for the mean.
#[test]
fn different_steps_are_interpolated_onto_a_grid() {
    let d = dir("aligned");
    let a = write(&d, "a.csv", &seed_log(0, &[0, 100, 200, 300]));
    let b = write(&d, "b.csv", &seed_log(1, &[0, 200, 300, 400]));
    let out = d.join("plots");
    let (code, err) = plot_two(&a, &b, &out);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("interpolated linearly onto multiples of 100 steps"), "{err}");
    let svg = std::fs::read_to_string(out.join("training_crashes.svg")).unwrap();
    assert!(legend_texts(&svg).contains("mean of 2, 100-step grid"), "{}", legend_texts(&svg));
    let logs = [TrainingLog::read(&a).unwrap(), TrainingLog::read(&b).unwrap()];
    assert_eq!(default_grid(&logs), 100.0);
    // Up to the shorter log's end; b at step 100 is halfway between its evaluations at 0 (1.0) and 200 (3.0).
    let s = summarise(&logs, |l| &l.hypervolume, Alignment::Grid(100.0));
    assert_eq!(s.steps, [0.0, 100.0, 200.0, 300.0]);
    assert!((s.mean[1] - (1.0 + 2.0) / 2.0).abs() < 1e-12, "{:?}", s.mean);
    assert_eq!(summarise(&logs, |l| &l.collisions, Alignment::SharedSteps).steps, [0.0, 200.0, 300.0]);
    // Trainer-like steps round to the schedule's 5 000.
    let c = write(&d, "c.csv", &seed_log(0, &[0, 5381, 10328, 15082]));
    let e = write(&d, "e.csv", &seed_log(1, &[0, 5579, 10101, 15300]));
    assert_eq!(default_grid(&[TrainingLog::read(&c).unwrap(), TrainingLog::read(&e).unwrap()]), 5000.0);
    let (code, err) =
        harness(&["plot-training", "--log", a.to_str().unwrap(), "--grid", "0", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--grid must be a positive number"), "{err}");
}

#[test]
fn bad_logs_are_refused_clearly() {
    let d = dir("bad");
    let out = d.join("plots");
    for (name, text, needles) in [
        ("empty.csv", "", vec!["empty.csv", "empty file"]),
        ("blank.csv", "\n  \n", vec!["blank.csv", "empty file"]),
        ("header_only.csv", "step,hypervolume,collisions,front_size\n", vec!["no evaluations"]),
        ("no_hv.csv", "step,collisions,front_size\n0,0,1\n", vec!["no_hv.csv", "no `hypervolume` column"]),
        (
            "text_cell.csv",
            "step,hypervolume,collisions,front_size\n0,1.5,0,3\n10,high,0,3\n",
            vec!["text_cell.csv:3", "`hypervolume` is `high`"],
        ),
        (
            "empty_cell.csv",
            "step,hypervolume,collisions,front_size\n0,1.5,,3\n",
            vec!["empty_cell.csv:2", "`collisions` is ``"],
        ),
        ("short_row.csv", "step,hypervolume,collisions,front_size\n0,1.5\n", vec!["short_row.csv:2", "2 cells"]),
        (
            "twice.csv",
            "step,hypervolume,collisions,front_size\n5,1,0,3\n6,1,0,3\n5,2,0,3\n",
            vec!["twice.csv:4", "step 5 already logged on line 2"],
        ),
        ("negative.csv", "step,hypervolume,collisions,front_size\n-1,1,0,3\n", vec!["negative.csv:2", "`step`"]),
        ("quote.csv", "step,hypervolume,collisions,front_size\n\"0,1,0,3\n", vec!["quote.csv:2", "unterminated"]),
    ] {
        let path = write(&d, name, text);
        let (code, err) = harness(&["plot-training", "--log", path.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert_eq!(code, 1, "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
        for needle in needles {
            assert!(err.contains(needle), "{name}: `{needle}` not in {err}");
        }
    }
    let (code, err) = harness(&["plot-training", "--log", "/nonexistent/log.csv", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(err.contains("/nonexistent/log.csv"), "{err}");
    let (code, err) = harness(&["plot-training", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "clap refuses a missing --log: {err}");
    assert!(!out.exists(), "nothing is written for a bad log");
}

#[test]
fn quoted_cells_crlf_and_a_bom_are_read() {
    let d = dir("quoted");
    let text = "\u{feff}\"note, free text\",step,hypervolume,collisions,front_size\r\n\"a, \"\"b\"\"\",0,1.25,0,2\r\n";
    let log = TrainingLog::read(&write(&d, "q.csv", text)).unwrap();
    assert_eq!(
        (log.steps.clone(), log.hypervolume.clone(), log.front_size.clone()),
        (vec![0.0], vec![1.25], vec![2.0])
    );
}

/// Two seeds far apart give a t(1) band of ±12.7 standard errors; collisions and hypervolume cannot be
/// negative, so the band stops at 0 and the axis shows no negative value.
#[test]
fn the_band_stops_at_zero() {
    let d = dir("zero");
    let a = write(&d, "a.csv", "step,hypervolume,collisions,front_size\n0,0.5,0,3\n100,1,2,3\n");
    let b = write(&d, "b.csv", "step,hypervolume,collisions,front_size\n0,12,90,3\n100,14,80,3\n");
    let out = d.join("plots");
    let (code, err) = plot_two(&a, &b, &out);
    assert_eq!(code, 0, "{err}");
    for name in ["training_hypervolume.svg", "training_crashes.svg"] {
        let svg = std::fs::read_to_string(out.join(name)).unwrap();
        assert_eq!(classes(&svg, "band"), 1, "{name}");
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let negative: Vec<&str> = doc
            .descendants()
            .filter_map(|n| n.text())
            .filter(|t| t.trim().parse::<f64>().is_ok_and(|v| v < 0.0))
            .collect();
        assert!(negative.is_empty(), "{name}: negative axis labels {negative:?}");
    }
}

fn plot_two(a: &Path, b: &Path, out: &Path) -> (i32, String) {
    harness(&[
        "plot-training",
        "--log",
        a.to_str().unwrap(),
        "--log",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}
