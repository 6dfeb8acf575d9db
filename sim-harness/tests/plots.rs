//! The SVG plots are well-formed XML for awkward inputs, carry one marker per point, name their legend entries and
//! escape caller text. With `PLOTS_DIR` set, one example of each plot is also written there for a visual check.

use sim_harness::plots::{
    BoxGroup, LabelledPoint, ParetoPoint, Series, boxplot_svg, boxplot_svg_keyed, curve_svg, fit_svg, pareto_svg,
};

/// Parses `svg` (panics with the document on failure) and returns the document for inspection.
fn parse(svg: &str) -> roxmltree::Document<'_> {
    match roxmltree::Document::parse(svg) {
        Ok(d) => d,
        Err(e) => panic!("not well-formed XML ({e}):\n{svg}"),
    }
}

fn count_class(doc: &roxmltree::Document, class: &str) -> usize {
    doc.descendants().filter(|n| n.attribute("class").is_some_and(|c| c.split(' ').any(|w| w == class))).count()
}

fn texts(doc: &roxmltree::Document) -> Vec<String> {
    doc.descendants().filter(|n| n.has_tag_name("text")).filter_map(|n| n.text().map(str::to_string)).collect()
}

fn has_no_data(svg: &str) -> bool {
    texts(&parse(svg)).iter().any(|t| t == "no data")
}

/// A front rising in both objectives (efficiency up, emissions up with ω), plus dominated points.
fn example_pareto() -> Vec<ParetoPoint> {
    let mut pts = Vec::new();
    for i in 0..21 {
        let w = i as f64 / 20.0;
        let x = 6.0 + 6.0 * w.powf(0.7);
        let y = 80.0 + 60.0 * w * w;
        let cluster = Some(if w < 0.3 {
            0
        } else if w < 0.7 {
            1
        } else {
            2
        });
        pts.push(ParetoPoint { x, y, omega: w, cluster, on_front: true });
        pts.push(ParetoPoint {
            x: x - 0.6 - 0.3 * (i % 3) as f64,
            y: y + 8.0 + (i % 4) as f64 * 3.0,
            omega: w,
            cluster: None,
            on_front: false,
        });
    }
    pts
}

fn example_baselines() -> Vec<LabelledPoint> {
    vec![
        LabelledPoint { x: 7.5, y: 120.0, label: "fixed-time".into() },
        LabelledPoint { x: 10.0, y: 130.0, label: "actuated".into() },
    ]
}

const NAMES: [&str; 3] = ["emission saving", "balanced", "performance"];

fn example_boxes() -> Vec<BoxGroup> {
    (0..12)
        .map(|i| {
            let w = i as f64 / 11.0;
            let mut v: Vec<f64> =
                (0..200).map(|k| 5.0 + 6.0 * w + ((k * 37 % 101) as f64 / 101.0 - 0.5) * 3.0).collect();
            v.push(20.0 - w * 3.0);
            v.push(0.5);
            BoxGroup {
                label: format!("ω={w:.2}"),
                values: v,
                colour_key: Some(if w < 0.3 {
                    0
                } else if w < 0.7 {
                    1
                } else {
                    2
                }),
            }
        })
        .collect()
}

fn example_curves() -> Vec<Series> {
    let xs: Vec<f64> = (0..=60).map(|i| i as f64 * 5000.0).collect();
    let hv: Vec<f64> = xs.iter().map(|x| 1.0e4 * (1.0 - (-x / 6.0e4).exp())).collect();
    let crash: Vec<f64> = xs.iter().map(|x| 3000.0 * (-x / 4.0e4).exp() + 200.0).collect();
    let band = |m: &[f64], f: f64| -> (Vec<f64>, Vec<f64>) {
        (m.iter().map(|v| v - f * v.abs().sqrt()).collect(), m.iter().map(|v| v + f * v.abs().sqrt()).collect())
    };
    let (lo, hi) = band(&hv, 8.0);
    let (clo, chi) = band(&crash, 10.0);
    vec![
        Series { label: "hypervolume".into(), xs: xs.clone(), mean: hv, lo, hi },
        Series { label: "crashes".into(), xs, mean: crash, lo: clo, hi: chi },
    ]
}

#[test]
fn pareto_normal_has_one_marker_per_point_and_legend_names() {
    let pts = example_pareto();
    let base = example_baselines();
    let svg = pareto_svg("Pareto front", "avg speed [m/s]", "CO2 [g]", &pts, &NAMES, &base);
    let doc = parse(&svg);
    assert_eq!(count_class(&doc, "point"), pts.len());
    assert_eq!(count_class(&doc, "baseline"), base.len());
    assert_eq!(count_class(&doc, "front"), pts.iter().filter(|p| p.on_front).count());
    let t = texts(&doc);
    for name in NAMES.iter().chain(["fixed-time", "actuated", "dominated"].iter()) {
        assert!(t.iter().any(|s| s == name), "legend lacks {name}");
    }
    assert!(t.iter().any(|s| s == "0.50"), "ω annotations missing");
}

#[test]
fn pareto_awkward_inputs_are_well_formed() {
    let nan = f64::NAN;
    let p = |x, y, on_front| ParetoPoint { x, y, omega: 0.5, cluster: Some(7), on_front };
    assert!(has_no_data(&pareto_svg("t", "x", "y", &[], &[], &[])));
    assert!(has_no_data(&pareto_svg("t", "x", "y", &[p(nan, 1.0, true), p(1.0, f64::INFINITY, false)], &[], &[])));
    let single = pareto_svg("t", "x", "y", &[p(1.0, 2.0, true)], &[], &[]);
    assert_eq!(count_class(&parse(&single), "point"), 1);
    let with_nan = [p(1.0, 2.0, true), p(nan, 3.0, true), p(2.0, 1.0, false), p(3.0, nan, true)];
    let svg = pareto_svg("t", "x", "y", &with_nan, &["a"], &[LabelledPoint { x: nan, y: 0.0, label: "b".into() }]);
    let doc = parse(&svg);
    assert_eq!(count_class(&doc, "point"), 2);
    assert_eq!(count_class(&doc, "baseline"), 0);
    assert!(!svg.contains("NaN") && !svg.contains("inf"));
    let huge = [p(-1.7e308, 1e-300, true), p(1.7e308, 1e300, true), p(0.0, -1e300, false)];
    let svg = pareto_svg("t", "x", "y", &huge, &[], &[LabelledPoint { x: 1e308, y: 0.0, label: "z".into() }]);
    assert_eq!(count_class(&parse(&svg), "point"), 3);
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
}

#[test]
fn labels_are_escaped() {
    let evil = "a<b & c>d \"q\" 'x' \u{0}\u{7}";
    let pts = [ParetoPoint { x: 1.0, y: 1.0, omega: 0.0, cluster: Some(0), on_front: true }];
    let base = [LabelledPoint { x: 2.0, y: 2.0, label: evil.into() }];
    let svgs = [
        pareto_svg(evil, evil, evil, &pts, &[evil], &base),
        boxplot_svg_keyed(
            evil,
            evil,
            &[BoxGroup { label: evil.into(), values: vec![1.0, 2.0], colour_key: Some(0) }],
            &[evil],
        ),
        fit_svg(evil, evil, evil, &[1.0, 2.0], &[1.0, 2.0], &[evil, evil], Some((1.0, 0.0)), None),
        curve_svg(
            evil,
            evil,
            evil,
            &[Series { label: evil.into(), xs: vec![1.0, 2.0], mean: vec![1.0, 2.0], lo: vec![], hi: vec![] }],
        ),
    ];
    for svg in &svgs {
        let doc = parse(svg);
        assert!(texts(&doc).iter().any(|t| t.contains("a<b & c>d")), "{svg}");
        assert!(svg.contains("a&lt;b &amp; c&gt;d"));
    }
}

#[test]
fn boxplot_awkward_inputs_are_well_formed() {
    let g = |label: &str, values: Vec<f64>| BoxGroup { label: label.into(), values, colour_key: None };
    assert!(has_no_data(&boxplot_svg("t", "y", &[])));
    assert!(has_no_data(&boxplot_svg("t", "y", &[g("a", vec![]), g("b", vec![f64::NAN])])));
    let doc_svg = boxplot_svg("t", "y", &[g("a", vec![3.0]), g("empty", vec![]), g("b", vec![1.0, f64::NAN, 2.0])]);
    let doc = parse(&doc_svg);
    assert_eq!(count_class(&doc, "box"), 3);
    assert_eq!(count_class(&doc, "median"), 2);
    let svg = boxplot_svg("t", "y", &[g("h", vec![-1.7e308, 1.7e308, 0.0, f64::INFINITY]), g("i", vec![1e-300])]);
    parse(&svg);
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
    let boxes = example_boxes();
    let doc_svg = boxplot_svg_keyed("t", "y", &boxes, &NAMES);
    let doc = parse(&doc_svg);
    assert_eq!(count_class(&doc, "box"), boxes.len());
    assert!(count_class(&doc, "outlier") >= boxes.len());
    let t = texts(&doc);
    assert!(NAMES.iter().all(|n| t.iter().any(|s| s == n)));
}

#[test]
fn fit_awkward_inputs_are_well_formed() {
    assert!(has_no_data(&fit_svg("t", "x", "y", &[], &[], &[], None, None)));
    assert!(has_no_data(&fit_svg("t", "x", "y", &[f64::NAN], &[1.0], &[], Some((f64::NAN, 1.0)), None)));
    let one = fit_svg("t", "x", "y", &[1.0], &[2.0], &["p"], Some((1.0, 1.0)), Some(&[(1.0, 1.5, 2.5)]));
    assert_eq!(count_class(&parse(&one), "point"), 1);
    let xs = [0.0, 1.0, f64::NAN, 3.0, 4.0];
    let ys = [1.0, f64::INFINITY, 2.0, 3.5, 4.0];
    let band: Vec<(f64, f64, f64)> =
        (0..5).map(|i| (i as f64, i as f64 - 1.0, if i == 2 { f64::NAN } else { i as f64 + 1.0 })).collect();
    let svg = fit_svg("t", "x", "y", &xs, &ys, &["a"], Some((0.8, 1.0)), Some(&band));
    let doc = parse(&svg);
    assert_eq!(count_class(&doc, "point"), 3);
    assert_eq!(count_class(&doc, "fit"), 1);
    assert_eq!(count_class(&doc, "band"), 1);
    let svg = fit_svg("t", "x", "y", &[-1e308, 1e308], &[1e308, -1e308], &[], Some((-1.0, 0.0)), None);
    parse(&svg);
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
}

#[test]
fn curve_awkward_inputs_are_well_formed() {
    let s = |xs: Vec<f64>, mean: Vec<f64>, lo: Vec<f64>, hi: Vec<f64>| Series { label: "s".into(), xs, mean, lo, hi };
    assert!(has_no_data(&curve_svg("t", "x", "y", &[])));
    assert!(has_no_data(&curve_svg("t", "x", "y", &[s(vec![], vec![], vec![], vec![])])));
    assert!(has_no_data(&curve_svg("t", "x", "y", &[s(vec![f64::NAN], vec![1.0], vec![], vec![])])));
    parse(&curve_svg("t", "x", "y", &[s(vec![1.0], vec![2.0], vec![1.0], vec![3.0])]));
    // Mismatched lengths and NaN holes.
    let svg = curve_svg(
        "t",
        "x",
        "y",
        &[s(vec![0.0, 1.0, 2.0, 3.0, 4.0], vec![1.0, f64::NAN, 2.0, 2.5], vec![0.5, 0.5, f64::NAN], vec![2.0; 7])],
    );
    parse(&svg);
    let svg = curve_svg("t", "x", "y", &[s(vec![0.0, 1e308], vec![-1.7e308, 1.7e308], vec![], vec![])]);
    parse(&svg);
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
    let doc_svg = curve_svg("t", "x", "y", &example_curves());
    let doc = parse(&doc_svg);
    assert_eq!(count_class(&doc, "series"), 2);
    assert_eq!(count_class(&doc, "band"), 2);
}

/// Writes one example of each plot to `$PLOTS_DIR` (skipped when unset) for a visual check.
#[test]
fn write_examples_when_asked() {
    let Some(dir) = std::env::var_os("PLOTS_DIR") else { return };
    let dir = std::path::PathBuf::from(dir);
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, svg: String| sim_harness::plots::write_svg(&dir.join(name), &svg).unwrap();
    write(
        "pareto.svg",
        pareto_svg(
            "Pareto front over ω",
            "average speed [m/s]",
            "CO₂ per step [g]",
            &example_pareto(),
            &NAMES,
            &example_baselines(),
        ),
    );
    write("boxplot.svg", boxplot_svg_keyed("Speed per Pareto policy", "speed [m/s]", &example_boxes(), &NAMES));
    let xs: Vec<f64> = (0..15).map(|i| i as f64).collect();
    let ys: Vec<f64> = xs.iter().map(|x| 2.0 + 0.9 * x + ((x * 7.0) % 5.0 - 2.0)).collect();
    let labels: Vec<String> = xs.iter().map(|x| format!("ω={:.2}", x / 14.0)).collect();
    let labels: Vec<&str> = labels.iter().map(String::as_str).collect();
    let band: Vec<(f64, f64, f64)> = xs.iter().map(|x| (*x, 0.9 * x + 2.0 - 1.5, 0.9 * x + 2.0 + 1.5)).collect();
    write(
        "fit.svg",
        fit_svg(
            "Δ_F per Pareto policy",
            "Pareto policy index",
            "Δ_F [s]",
            &xs,
            &ys,
            &labels,
            Some((0.9, 2.0)),
            Some(&band),
        ),
    );
    write("curve.svg", curve_svg("Training", "training steps", "value", &example_curves()));
    write("empty.svg", curve_svg("Nothing", "x", "y", &[]));
}
