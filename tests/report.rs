//! `fbm report`: the paper's protocol on hand-computed cases, outputs, and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use fbm::report::{self, Scores, evaluate, stats::Bootstrap, summary};

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fbm-report-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Two methods on walker/noisy, tasks stand and run, seeds 0 and 1, steps 10 and 20, 4 episodes each.
/// Episode returns are chosen so each cell's IQM (cut 1 of 4 each side → mean of the middle two) is `v`.
fn tidy_csv() -> String {
    let mut s = String::from("step,method,domain,setting,task,seed,episode,return,extra\n");
    let cells = [
        // method, task, seed, step, IQM
        ("fb", "stand", 0, 10, 100.0),
        ("fb", "stand", 1, 10, 200.0),
        ("fb", "run", 0, 10, 10.0),
        ("fb", "run", 1, 10, 30.0),
        ("fb", "stand", 0, 20, 300.0),
        ("fb", "stand", 1, 20, 100.0),
        ("fb", "run", 0, 20, 50.0),
        ("fb", "run", 1, 20, 70.0),
        ("fbm", "stand", 0, 10, 400.0),
        ("fbm", "stand", 1, 10, 600.0),
        ("fbm", "run", 0, 10, 60.0),
        ("fbm", "run", 1, 10, 80.0),
        ("fbm", "stand", 0, 20, 300.0),
        ("fbm", "stand", 1, 20, 500.0),
        ("fbm", "run", 0, 20, 40.0),
        ("fbm", "run", 1, 20, 40.0),
    ];
    for (m, t, seed, step, v) in cells {
        // outliers at both ends are cut by the IQM
        for (e, r) in [v - 1000.0, v - 1.0, v + 1.0, v + 5000.0]
            .into_iter()
            .enumerate()
        {
            s += &format!("{step},{m},walker,noisy,{t},{seed},{e},{r},x\n");
        }
    }
    s
}

#[test]
fn protocol_selects_steps_and_aggregates_as_specified() {
    let dir = tmpdir("protocol");
    let f = dir.join("scores.csv");
    std::fs::write(&f, tidy_csv()).unwrap();
    let records = report::read_scores_csv(&f).unwrap();
    assert_eq!(records.len(), 64);
    let results = evaluate(&Scores::from_records(&records), None).unwrap();
    let fb = results.iter().find(|r| r.method == "fb").unwrap();
    let fbm = results.iter().find(|r| r.method == "fbm").unwrap();
    // fb: step 10 all-task = mean over seeds of (stand+run)/2 = ((100+10)/2 + (200+30)/2)/2 = 85;
    //     step 20 = ((300+50)/2 + (100+70)/2)/2 = 130 → 20
    assert_eq!(fb.curve[&10], 85.0);
    assert_eq!(fb.curve[&20], 130.0);
    assert_eq!(fb.selected_step, 20);
    assert_eq!(fb.task_scores["stand"], vec![300.0, 100.0]);
    // fbm: step 10 = ((400+60)/2 + (600+80)/2)/2 = 285; step 20 = ((300+40)/2 + (500+40)/2)/2 = 220 → 10
    assert_eq!(fbm.selected_step, 10);
    assert_eq!(fbm.task_scores["run"], vec![60.0, 80.0]);
    // aggregate IQM over the 4 values (2 tasks × 2 seeds): n = 4, cut 1 each side
    let rows = summary(
        &results,
        Bootstrap {
            reps: 3000,
            ci: 0.95,
            seed: 1,
        },
    );
    let all_fb = rows
        .iter()
        .find(|r| r.method == "fb" && r.group == "all")
        .unwrap();
    assert_eq!(all_fb.iqm, (70.0 + 100.0) / 2.0); // sorted 50, 70, 100, 300
    assert!(all_fb.ci_low <= all_fb.iqm && all_fb.iqm <= all_fb.ci_high);
    assert_eq!(all_fb.n_runs, 2);
    assert!(
        rows.iter()
            .any(|r| r.method == "fbm" && r.group == "walker/noisy")
    );
    // the table: mean ± std (population) over seeds, best in bold
    let (md, _) = report::tables_md(&results, &rows, None, None);
    assert!(
        md.contains("| walker | noisy | stand | 200.0 ± 100.0 | **500.0 ± 100.0** |"),
        "{md}"
    );
    assert!(
        md.contains("| walker | noisy | run | 60.0 ± 10.0 | **70.0 ± 10.0** |"),
        "{md}"
    );
    // the learning curves, from the all-task scores worked out above: fb selects 20, fbm 10
    for want in [
        "| environment | setting | method | seeds | 10 | 20 |",
        "| walker | noisy | fb | 2 | 85.0 | **130.0** |",
        "| walker | noisy | fbm | 2 | **285.0** | 220.0 |",
    ] {
        assert!(md.contains(want), "missing {want:?} in\n{md}");
    }
    // normalised by fb: fb's per-task means at its step are stand 200, run 60
    let norm = evaluate(&Scores::from_records(&records), Some("fb")).unwrap();
    let fbm_n = norm.iter().find(|r| r.method == "fbm").unwrap();
    assert_eq!(
        fbm_n.selected_step, 10,
        "step selection is made on raw scores"
    );
    assert_eq!(fbm_n.task_scores["stand"], vec![2.0, 3.0]);
    assert!((fbm_n.task_scores["run"][0] - 1.0).abs() < 1e-12);
    let fb_n = norm.iter().find(|r| r.method == "fb").unwrap();
    assert_eq!(fb_n.task_scores["stand"], vec![1.5, 0.5]);
    // probability of improvement fbm over fb at the selected steps: stand {400,600} vs {300,100} → 1;
    // run {60,80} vs {50,70} → (1 + 1 + 0 + 1)/4 = 0.75; mean 0.875
    let p = report::improvement(
        &results,
        "fbm",
        "fb",
        None,
        Bootstrap {
            reps: 500,
            ci: 0.95,
            seed: 0,
        },
    )
    .unwrap();
    assert_eq!(p.probability, 0.875);
    assert_eq!(p.columns, 2);
}

/// `--select last` reads each group at its last evaluated step, and the oracle that normalises it too; worked
/// out by hand from `tidy_csv`'s cells (fbm's best step is 10, its last 20; fb's best and last are both 20).
#[test]
fn a_report_read_at_the_last_step_takes_every_group_there() {
    use fbm::report::{StepRule, evaluate_at};
    let dir = tmpdir("last");
    let f = dir.join("scores.csv");
    std::fs::write(&f, tidy_csv()).unwrap();
    let records = report::read_scores_csv(&f).unwrap();
    let scores = Scores::from_records(&records);
    let last = evaluate_at(&scores, None, StepRule::Last).unwrap();
    let fbm = last.iter().find(|r| r.method == "fbm").unwrap();
    assert_eq!(fbm.selected_step, 20);
    assert_eq!(fbm.task_scores["stand"], vec![300.0, 500.0]);
    assert_eq!(fbm.task_scores["run"], vec![40.0, 40.0]);
    let best = evaluate(&scores, None).unwrap();
    assert_eq!(
        best.iter()
            .find(|r| r.method == "fbm")
            .unwrap()
            .selected_step,
        10
    );
    // normalised by fbm: at its last step fbm's stand mean is (300 + 500) / 2 = 400, run 40, so fb's stand
    // at 20 ({300, 100}) becomes {0.75, 0.25} and its run ({50, 70}) {1.25, 1.75}; read at fbm's best step
    // (stand 500, run 70) they would be {0.6, 0.2} and {0.714.., 1}
    let norm = evaluate_at(&scores, Some("fbm"), StepRule::Last).unwrap();
    let fb = norm.iter().find(|r| r.method == "fb").unwrap();
    assert_eq!(fb.task_scores["stand"], vec![0.75, 0.25]);
    assert_eq!(fb.task_scores["run"], vec![1.25, 1.75]);
    // the CLI: the all-task IQM of fbm at step 20 is the IQM of {300, 500, 40, 40} = (40 + 300) / 2 = 170,
    // the tables say which step rule they used, report.json records it
    let out = dir.join("report");
    let o = report_scores(
        &f,
        &out,
        &[
            "--reps",
            "500",
            "--select",
            "last",
            "--json",
            "--no-figures",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let all_fbm = printed
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "fbm" && r["group"] == "all")
        .unwrap();
    assert_eq!(all_fbm["iqm"], 170.0);
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("at each group's last evaluated step"), "{md}");
    assert!(
        md.contains("| walker | noisy | fbm | 2 | 285.0 | **220.0** |"),
        "{md}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(meta["select"], "last");
    // an unknown rule is refused with the two it knows, and writes nothing
    let bad = dir.join("bad");
    let o = report_scores(&f, &bad, &["--select", "first"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("'first': expected `best`") && err.contains("`last`"),
        "{err}"
    );
    assert!(!bad.exists());
}

fn fbm_cmd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_fbm"))
        .args(args)
        .output()
        .unwrap()
}

fn is_png(p: &Path) -> bool {
    std::fs::read(p)
        .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n") && b.len() > 5000)
        .unwrap_or(false)
}

#[test]
fn cli_report_writes_tables_summary_and_figures() {
    let dir = tmpdir("cli");
    let f = dir.join("scores.csv");
    std::fs::write(&f, tidy_csv()).unwrap();
    let out = dir.join("report");
    let o = fbm_cmd(&[
        "report",
        "--scores",
        f.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--reps",
        "2000",
        "--poi",
        "fbm:fb",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(printed, written);
    for row in written.as_array().unwrap() {
        let keys: Vec<&str> = row
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(
            keys,
            ["method", "group", "iqm", "ci_low", "ci_high", "n_runs"]
        );
    }
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert!(csv.starts_with("method,group,iqm,ci_low,ci_high,n_runs\n"));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(meta["bootstrap"]["reps"], 2000);
    assert_eq!(meta["probability_of_improvement"][0]["probability"], 0.875);
    for name in ["curves_all", "curves_walker_noisy", "aggregate"] {
        assert!(is_png(&out.join(format!("{name}.png"))), "{name}.png");
        let svg = std::fs::read_to_string(out.join(format!("{name}.svg"))).unwrap();
        assert!(
            svg.contains("<svg") && svg.contains("fbm"),
            "{name}.svg has no legend"
        );
    }
    // the same run directories give the same summary
    let runs = dir.join("runs");
    let mut run_dirs = Vec::new();
    for rec in report::read_scores_csv(&f).unwrap() {
        let d = runs.join(format!("{}_{}", rec.method, rec.seed));
        if !d.exists() {
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(
                d.join("run.json"),
                serde_json::json!({"method": rec.method, "domain": rec.domain, "setting": rec.setting, "seed": rec.seed}).to_string(),
            )
            .unwrap();
            std::fs::write(d.join("eval.csv"), "step,task,episode,return\n").unwrap();
            run_dirs.push(d.clone());
        }
        let mut text = std::fs::read_to_string(d.join("eval.csv")).unwrap();
        text += &format!("{},{},{},{}\n", rec.step, rec.task, rec.episode, rec.ret);
        std::fs::write(d.join("eval.csv"), text).unwrap();
    }
    let out2 = dir.join("report2");
    let mut args = vec!["report".to_string()];
    args.extend(run_dirs.iter().map(|d| d.to_string_lossy().into_owned()));
    args.extend(
        [
            "--out",
            out2.to_str().unwrap(),
            "--reps",
            "2000",
            "--json",
            "--no-figures",
        ]
        .map(String::from),
    );
    let o = Command::new(env!("CARGO_BIN_EXE_fbm"))
        .args(&args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let from_runs: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(from_runs, printed);
}

#[test]
fn bad_input_names_file_and_line() {
    let dir = tmpdir("bad");
    let cases = [
        (
            "nocol.csv",
            "method,domain,setting,task,seed,step,episode\nfb,walker,noisy,stand,0,10,0\n",
            "nocol.csv:1: missing column 'return'",
        ),
        (
            "nonnum.csv",
            "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy,stand,0,10,0,5\nfb,walker,noisy,stand,0,10,1,abc\n",
            "nonnum.csv:3: return 'abc' is not a finite number",
        ),
        (
            "fields.csv",
            "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy\n",
            "fields.csv:2: 3 fields",
        ),
        (
            "seed.csv",
            "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy,stand,-1,10,0,5\n",
            "seed.csv:2: seed '-1'",
        ),
        (
            "nan.csv",
            "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy,stand,0,10,0,NaN\n",
            "nan.csv:2: return 'NaN'",
        ),
    ];
    for (name, body, want) in cases {
        let f = dir.join(name);
        std::fs::write(&f, body).unwrap();
        let out = dir.join(format!("out_{name}"));
        let o = fbm_cmd(&[
            "report",
            "--scores",
            f.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(1));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{err}");
        assert!(!out.exists(), "no report folder on failure");
    }
    let empty_run = dir.join("run_without_eval");
    std::fs::create_dir_all(&empty_run).unwrap();
    let o = fbm_cmd(&[
        "report",
        empty_run.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("run_without_eval/eval.csv") && err.contains("not a run directory"),
        "{err}"
    );
    // a missing task in one seed is a protocol error, named
    let f = dir.join("ragged.csv");
    std::fs::write(&f, "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy,stand,0,10,0,5\nfb,walker,noisy,run,0,10,0,5\nfb,walker,noisy,stand,1,10,0,5\n").unwrap();
    let o = fbm_cmd(&[
        "report",
        "--scores",
        f.to_str().unwrap(),
        "--out",
        dir.join("o2").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("seed 1 has no evaluation of task run"));
}

/// One score per (method, setting): four equal episodes, so every mean, std, IQM and CI is the value itself.
fn one_task_csv(cells: &[(&str, &str, f64)]) -> String {
    let mut s = String::from("method,domain,setting,task,seed,step,episode,return\n");
    for (m, setting, v) in cells {
        for e in 0..4 {
            s += &format!("{m},walker,{setting},stand,0,10,{e},{v}\n");
        }
    }
    s
}

#[test]
fn reference_means_stand_beside_the_cells_in_the_papers_column_order() {
    let dir = tmpdir("reference");
    let f = dir.join("scores.csv");
    let cells = [
        ("mdp", "none", 900.0),
        ("zeta", "noisy", 50.0),
        ("fbm", "noisy", 400.0),
        ("fb_stack", "noisy", 300.0),
        ("hilp", "noisy", 200.0),
        ("fb", "noisy", 100.0),
    ];
    std::fs::write(&f, one_task_csv(&cells)).unwrap();
    let reference = dir.join("paper.csv");
    std::fs::write(
        &reference,
        "method,domain,setting,task,mean,std\nfb,walker,noisy,stand,339,47\nfbm,walker,noisy,stand,434.5,\n\
         fbm,walker,noisy,overall,711,21\nmdp,walker,none,stand,871,43\nhilp,cheetah,noisy,run,5,1\n",
    )
    .unwrap();
    let out = dir.join("report");
    let o = fbm_cmd(&[
        "report",
        "--scores",
        f.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--reps",
        "200",
        "--no-figures",
        "--reference",
        reference.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("4 of its 5 published cells"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    for want in [
        "| environment | setting | task | fb | hilp | fb_stack | fbm | zeta | mdp |",
        "| walker | noisy | stand | 100.0 ± 0.0 (339 ± 47) | 200.0 ± 0.0 | 300.0 ± 0.0 | **400.0 ± 0.0** (434.5) | 50.0 ± 0.0 | – |",
        "| walker | none | stand | – | – | – | – | – | **900.0 ± 0.0** (871 ± 43) |",
        "| walker | noisy | **IQM (95% CI)** | 100.0 [100.0, 100.0] | 200.0 [200.0, 200.0] | 300.0 [300.0, 300.0] | **400.0 [400.0, 400.0]** (711 ± 21) | 50.0 [50.0, 50.0] | – |",
        "paper.csv`",
    ] {
        assert!(md.contains(want), "missing {want:?} in\n{md}");
    }
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(meta["reference"], reference.to_str().unwrap());
    // bad reference files are refused before any folder is made
    let bad = [
        (
            "nan_mean.csv",
            "method,domain,setting,task,mean\nfb,walker,noisy,stand,abc\n",
            "nan_mean.csv:2: mean 'abc' is not a finite number",
        ),
        (
            "twice.csv",
            "method,domain,setting,task,mean\nfb,walker,noisy,stand,1\nfb,walker,noisy,stand,2\n",
            "twice.csv:3: fb walker noisy stand is given a second time",
        ),
        (
            "nomean.csv",
            "method,domain,setting,task\nfb,walker,noisy,stand\n",
            "nomean.csv:1: missing column 'mean'",
        ),
    ];
    for (name, body, want) in bad {
        let r = dir.join(name);
        std::fs::write(&r, body).unwrap();
        let out = dir.join(format!("out_{name}"));
        let args = [
            "report",
            "--scores",
            f.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-figures",
            "--reference",
            r.to_str().unwrap(),
        ];
        let o = fbm_cmd(&args);
        assert_eq!(o.status.code(), Some(1), "{name}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{name}: {err}");
        assert!(!out.exists(), "{name}: no report folder on failure");
    }
}

/// The paper's figures show scores divided by its oracle's: with `--normalise-by mdp`, each published cell
/// is divided by the published oracle's mean on the same task (here its one setting, `none`, as the report
/// matches its own groups), its std by the same mean, an `overall` row by the oracle's `overall`; a cell
/// with no published oracle is left out of the count. The figures carry the same ratios: a dashed line per
/// method on the curves, a diamond per interval on the aggregate figure.
#[test]
fn a_normalised_report_divides_the_reference_by_its_oracle() {
    let dir = tmpdir("reference_normalised");
    let f = dir.join("scores.csv");
    std::fs::write(
        &f,
        one_task_csv(&[("mdp", "none", 900.0), ("fb", "noisy", 450.0)]),
    )
    .unwrap();
    let reference = dir.join("paper.csv");
    std::fs::write(
        &reference,
        "method,domain,setting,task,mean,std\nmdp,walker,none,stand,800,40\nmdp,walker,none,overall,600,\n\
         fb,walker,noisy,stand,200,40\nfb,walker,noisy,overall,300,\nhilp,cheetah,noisy,run,5,1\n",
    )
    .unwrap();
    let out = dir.join("report");
    let o = report_scores(
        &f,
        &out,
        &[
            "--reps",
            "100",
            "--curve-reps",
            "50",
            "--normalise-by",
            "mdp",
            "--reference",
            reference.to_str().unwrap(),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("4 of its 4 published cells"), "{err}");
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    for want in [
        "| walker | noisy | stand | **0.50 ± 0.00** (0.25 ± 0.05) | – |",
        "| walker | none | stand | – | **1.00 ± 0.00** (1.00 ± 0.05) |",
        "| walker | noisy | **IQM (95% CI)** | **0.50 [0.50, 0.50]** (0.50) | – |",
        "over the published oracle's",
    ] {
        assert!(md.contains(want), "missing {want:?} in\n{md}");
    }
    let curves = std::fs::read_to_string(out.join("curves_walker_noisy.svg")).unwrap();
    assert!(curves.contains("paper: fb / noisy (0.50)"), "{curves}");
    // a diamond (a polyline) on each of the two (method, group) intervals the reference has, and one in
    // the legend; none without a reference
    let legend = |svg: &str| svg.lines().any(|l| l.trim() == "paper");
    let polylines = |svg: &str| svg.matches("<polyline").count();
    let aggregate = std::fs::read_to_string(out.join("aggregate.svg")).unwrap();
    assert!(legend(&aggregate));
    let plain = dir.join("plain");
    let o = report_scores(
        &f,
        &plain,
        &[
            "--reps",
            "100",
            "--curve-reps",
            "50",
            "--normalise-by",
            "mdp",
        ],
    );
    assert!(o.status.success());
    let without = std::fs::read_to_string(plain.join("aggregate.svg")).unwrap();
    assert!(!legend(&without));
    assert_eq!(polylines(&aggregate), polylines(&without) + 3);
    // one run per group gives point intervals: each of the four (method, group) rows, "all" included, is
    // drawn as a dot in its method's colour as well
    assert_eq!(aggregate.matches("<circle").count(), 4);
}

/// Two run directories of the same run (a sweep re-run, or one run on two backends) are refused, naming both;
/// so is an episode recorded twice, in a run's eval.csv or in a scores file.
#[test]
fn duplicate_runs_and_repeated_episodes_are_refused() {
    let dir = tmpdir("dups");
    let run = |name: &str, seed: u64, eval: &str| {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(
            d.join("run.json"),
            format!(
                r#"{{"method": "fb", "domain": "walker", "setting": "noisy", "seed": {seed}}}"#
            ),
        )
        .unwrap();
        std::fs::write(d.join("eval.csv"), eval).unwrap();
        d
    };
    let eval =
        "step,task,episode,return,setting\n0,walker_run,0,10,noisy\n0,walker_run,1,12,noisy\n";
    let a = run("ndarray", 0, eval);
    let b = run("fused", 0, eval);
    let c = run("seed1", 1, eval);
    let e = report::read_run_dirs(&[&a, &c, &b])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&b.join("run.json").display().to_string())
            && e.contains(&format!("the same run as {}", a.display()))
            && e.contains("seed 0"),
        "{e}"
    );
    assert_eq!(report::read_run_dirs(&[&a, &c]).unwrap().len(), 4);
    let out = fbm_cmd(&[
        "report",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        dir.join("r").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(!dir.join("r").exists());

    let twice = run("twice", 2, &format!("{eval}0,walker_run,1,12,noisy\n"));
    let e = report::read_run_dirs(&[&twice]).unwrap_err().to_string();
    assert!(
        e.contains("eval.csv:4:") && e.contains("recorded twice (first on line 3)"),
        "{e}"
    );
    let scores = dir.join("scores.csv");
    std::fs::write(
        &scores,
        "method,domain,setting,task,seed,step,episode,return\nfb,walker,noisy,run,0,0,0,1\nfb,walker,noisy,run,0,0,0,2\n",
    )
    .unwrap();
    let e = report::read_scores_csv(&scores).unwrap_err().to_string();
    assert!(
        e.contains("scores.csv:3:") && e.contains("recorded twice"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The exact bootstrap distribution of a statistic over independently resampled columns of two runs each:
/// every column's resample is one of four equally likely index pairs. Returns (value, probability) sorted
/// by value, equal values merged.
fn exact_distribution(columns: &[Vec<f64>], stat: &dyn Fn(&[Vec<f64>]) -> f64) -> Vec<(f64, f64)> {
    assert!(columns.iter().all(|c| c.len() == 2));
    let k = columns.len();
    let mut out: Vec<(f64, f64)> = Vec::new();
    for code in 0..4usize.pow(k as u32) {
        let resampled: Vec<Vec<f64>> = (0..k)
            .map(|m| {
                let pick = (code >> (2 * m)) & 3; // the index pair of column m
                vec![columns[m][pick & 1], columns[m][pick >> 1]]
            })
            .collect();
        out.push((stat(&resampled), 1.0 / 4f64.powi(k as i32)));
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut merged: Vec<(f64, f64)> = Vec::new();
    for (v, p) in out {
        match merged.last_mut() {
            Some((w, q)) if (*w - v).abs() < 1e-12 => *q += p,
            _ => merged.push((v, p)),
        }
    }
    merged
}

/// The q-quantile (0 < q < 1) of a discrete distribution, asserted to lie well inside one atom (at least
/// `margin` of probability from its edges), where an empirical percentile of many replicates is that atom.
fn quantile(dist: &[(f64, f64)], q: f64, margin: f64) -> f64 {
    let mut cum = 0.0;
    for &(v, p) in dist {
        if q < cum + p {
            assert!(
                q - cum > margin && cum + p - q > margin,
                "quantile {q} within {margin} of an atom's edge ({cum}, {})",
                cum + p
            );
            return v;
        }
        cum += p;
    }
    dist.last().unwrap().0
}

/// The stratified bootstrap pinned exactly: with two runs per column, its distribution is enumerable (4 index
/// pairs per column), so a percentile interval from 50,000 replicates is a closed-form quantile of it. IQM
/// over 2 runs × 2 tasks (n = 4, one cut per side: the mean of the middle two), and P(X > Y) with X and Y
/// resampled independently (rliable's StratifiedIndependentBootstrap).
#[test]
fn stratified_bootstrap_intervals_equal_the_enumerated_distribution() {
    use fbm::report::stats::{iqm_ci, probability_of_improvement, probability_of_improvement_ci};
    // columns = tasks, two runs (seeds) each
    let x = vec![vec![0.10, 0.70], vec![0.40, 0.95]];
    let y = vec![vec![0.30, 0.50], vec![0.20, 0.90]];
    let iqm_direct = |cols: &[Vec<f64>]| {
        let mut v: Vec<f64> = cols.iter().flatten().copied().collect();
        v.sort_by(f64::total_cmp);
        (v[1] + v[2]) / 2.0
    };
    let dist = exact_distribution(&x, &iqm_direct);
    for (ci, margin) in [(0.95, 0.01), (0.8, 0.01)] {
        let got = iqm_ci(
            &x,
            Bootstrap {
                reps: 50_000,
                ci,
                seed: 3,
            },
        );
        let a = (1.0 - ci) / 2.0;
        assert_eq!(got.point, iqm_direct(&x));
        assert_eq!(got.point, (0.40 + 0.70) / 2.0);
        let (lo, hi) = (quantile(&dist, a, margin), quantile(&dist, 1.0 - a, margin));
        assert!(
            (got.low - lo).abs() < 1e-12 && (got.high - hi).abs() < 1e-12,
            "ci {ci}: {got:?}, exact [{lo}, {hi}]"
        );
    }
    // P(X > Y): per task the Mann–Whitney count over the 2 × 2 pairs, averaged over tasks; written out:
    // task 0: 0.10 beats neither, 0.70 beats both (2 of 4); task 1: 0.40 beats 0.20, 0.95 beats both (3 of 4)
    assert_eq!(
        probability_of_improvement(&x, &y),
        (2.0 / 4.0 + 3.0 / 4.0) / 2.0
    );
    let poi_direct = |cols: &[Vec<f64>]| {
        let (xs, ys) = cols.split_at(2);
        let mut total = 0.0;
        for m in 0..2 {
            let mut u = 0.0;
            for a in &xs[m] {
                for b in &ys[m] {
                    u += if a > b {
                        1.0
                    } else if a == b {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
            total += u / 4.0;
        }
        total / 2.0
    };
    let both: Vec<Vec<f64>> = x.iter().chain(&y).cloned().collect();
    let dist = exact_distribution(&both, &poi_direct);
    let got = probability_of_improvement_ci(
        &x,
        &y,
        Bootstrap {
            reps: 50_000,
            ci: 0.95,
            seed: 5,
        },
    );
    let (lo, hi) = (quantile(&dist, 0.025, 0.005), quantile(&dist, 0.975, 0.005));
    assert_eq!(got.point, 0.625);
    assert!(
        (got.low - lo).abs() < 1e-12 && (got.high - hi).abs() < 1e-12,
        "{got:?}, exact [{lo}, {hi}]"
    );
}

/// `fbm report --scores SCORES --out OUT` with `extra` arguments.
fn report_scores(
    scores: &std::path::Path,
    out: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "report",
        "--scores",
        scores.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    fbm_cmd(&args)
}

/// `--rename` puts Table 4-mini's two oracles in one column: the ×2.0-trained `mdp_2x` cells become `mdp`,
/// and Table 3-mini's `mdp` cells (setting `none`) become the interpolation setting `dynamics_1x`, while
/// another method's `none` is untouched (the `@mdp` filter reads the label before renaming); a rename that
/// matches nothing is said on stderr; a malformed one is refused.
#[test]
fn rename_relabels_methods_and_settings_before_the_statistics() {
    let dir = tmpdir("rename");
    let f = dir.join("scores.csv");
    let cells = [
        ("mdp", "none", 900.0),
        ("mdp_2x", "dynamics_2x", 500.0),
        ("fb", "dynamics_1x", 100.0),
        ("fb", "none", 50.0),
    ];
    std::fs::write(&f, one_task_csv(&cells)).unwrap();
    let run = |extra: &[&str], name: &str| {
        let args = [&["--reps", "200", "--no-figures", "--json"], extra].concat();
        report_scores(&f, &dir.join(name), &args)
    };
    let o = run(
        &[
            "--rename",
            "method:mdp_2x=mdp",
            "--rename",
            "setting@mdp:none=dynamics_1x",
        ],
        "ok",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let groups = |m: &str| -> Vec<(String, f64)> {
        rows.as_array()
            .unwrap()
            .iter()
            .filter(|r| r["method"] == m && r["group"] != "all")
            .map(|r| {
                (
                    r["group"].as_str().unwrap().to_string(),
                    r["iqm"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(
        groups("mdp"),
        [
            ("walker/dynamics_1x".to_string(), 900.0),
            ("walker/dynamics_2x".to_string(), 500.0)
        ]
    );
    assert!(groups("mdp_2x").is_empty());
    assert_eq!(
        groups("fb"),
        [
            ("walker/dynamics_1x".to_string(), 100.0),
            ("walker/none".to_string(), 50.0)
        ]
    );
    // a rename that matches nothing is said, and the report is written without it
    let o = run(&["--rename", "method:mdp_3x=mdp"], "unmatched");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--rename matched nothing: no record has method 'mdp_3x'"),
        "{err}"
    );
    for (bad, want) in [
        ("colour:a=b", "expected FIELD:FROM=TO"),
        ("setting@:none=x", "expected FIELD:FROM=TO"),
    ] {
        let o = run(&["--rename", bad], "bad");
        assert!(!o.status.success(), "{bad}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{bad}: {err}");
    }
}

/// A `--poi` pair naming a method with no record (a sweep whose cells of it have not run yet) is said on
/// stderr and left out of the report, while the other pairs are computed: here fb beats hilp in every
/// column, so P(fb > hilp) is 1.
#[test]
fn a_poi_pair_without_records_is_said_and_left_out() {
    let dir = tmpdir("poi_missing");
    let f = dir.join("scores.csv");
    std::fs::write(
        &f,
        one_task_csv(&[("fb", "none", 100.0), ("hilp", "none", 50.0)]),
    )
    .unwrap();
    let out = dir.join("out");
    let o = report_scores(
        &f,
        &out,
        &[
            "--reps",
            "200",
            "--no-figures",
            "--poi",
            "fbm:fb",
            "--poi",
            "fb:hilp",
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("--poi fbm:fb left out: no record has method 'fbm'"),
        "{err}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let poi = meta["probability_of_improvement"].as_array().unwrap();
    assert_eq!(poi.len(), 1, "{poi:?}");
    assert_eq!(
        (poi[0]["a"].as_str(), poi[0]["b"].as_str()),
        (Some("fb"), Some("hilp"))
    );
    assert_eq!(poi[0]["probability"].as_f64(), Some(1.0));
}

/// Table 4 reads P(A > B) per dynamics setting: a pair whose methods share two settings gets, after the
/// pooled value, one per setting over that setting's columns. Here fb beats hilp in every episode at ×1.0
/// and loses in every one at ×2.0, so the two are 1 and 0 and the pooled one (two columns) 0.5.
#[test]
fn a_poi_pair_is_also_given_per_setting() {
    let dir = tmpdir("poi_settings");
    let f = dir.join("scores.csv");
    std::fs::write(
        &f,
        one_task_csv(&[
            ("fb", "dynamics_1x", 100.0),
            ("hilp", "dynamics_1x", 50.0),
            ("fb", "dynamics_2x", 50.0),
            ("hilp", "dynamics_2x", 100.0),
        ]),
    )
    .unwrap();
    let out = dir.join("out");
    let o = report_scores(
        &f,
        &out,
        &["--reps", "200", "--no-figures", "--poi", "fb:hilp"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("P(fb > hilp) in dynamics_2x = 0.000"),
        "{stdout}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let got: Vec<(Option<&str>, Option<f64>, Option<u64>)> = meta["probability_of_improvement"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["setting"].as_str(),
                p["probability"].as_f64(),
                p["columns"].as_u64(),
            )
        })
        .collect();
    assert_eq!(
        got,
        [
            (None, Some(0.5), Some(2)),
            (Some("dynamics_1x"), Some(1.0), Some(1)),
            (Some("dynamics_2x"), Some(0.0), Some(1)),
        ]
    );
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(
        md.contains("| fb | hilp | dynamics_1x | 1.000 [1.000, 1.000] | 1 |"),
        "{md}"
    );
}

/// `scripts/table4_statements.py` reads a report's `summary.csv` and the paper's Table 4 and marks each of
/// the paper's Table 4 statements per group by disjoint 95% intervals (3 seeds, so no interval is a point).
/// The fixture puts each verdict in a known place: at ×1.0 FB overlaps the oracle (statement 1 holds),
/// HILP is below everyone (2 holds), FB-stack is above FB where the paper has it below (3 reversed) and FB-M
/// below FB-stack (4 reversed); at ×2.0 HILP is above FB (2 reversed), FB-stack above FB as in the paper
/// (3 holds) and FB-M at or above every baseline (4 holds); on quadruped ×2.0 FB-M is above the oracle
/// (5 holds); cheetah has no cells (pending), nor does anything have a fourth seed. On quadruped at ×1.0 HILP
/// is above FB with 3 seeds while FB-M has 1: statement 2 is already reversed (said so), statement 4 waits.
#[test]
fn table4_statements_are_marked_from_the_intervals() {
    let dir = tmpdir("statements");
    let f = dir.join("scores.csv");
    let mut csv = String::from("method,domain,setting,task,seed,step,episode,return\n");
    let cells = [
        ("mdp", "walker", "dynamics_1x", 100.0),
        ("fb", "walker", "dynamics_1x", 101.0),
        ("hilp", "walker", "dynamics_1x", 50.0),
        ("fb_stack", "walker", "dynamics_1x", 200.0),
        ("fbm", "walker", "dynamics_1x", 150.0),
        ("mdp", "walker", "dynamics_2x", 100.0),
        ("fb", "walker", "dynamics_2x", 100.0),
        ("hilp", "walker", "dynamics_2x", 300.0),
        ("fb_stack", "walker", "dynamics_2x", 200.0),
        ("fbm", "walker", "dynamics_2x", 301.0),
        ("mdp", "quadruped", "dynamics_2x", 100.0),
        ("fbm", "quadruped", "dynamics_2x", 300.0),
    ];
    let one_seed = [
        ("hilp", "quadruped", "dynamics_1x", 300.0, 3),
        ("fb", "quadruped", "dynamics_1x", 100.0, 3),
        ("fb_stack", "quadruped", "dynamics_1x", 100.0, 3),
        ("fbm", "quadruped", "dynamics_1x", 100.0, 1),
    ];
    let all = cells
        .iter()
        .map(|&(m, d, s, v)| (m, d, s, v, 3))
        .chain(one_seed);
    for (m, d, setting, v, seeds) in all {
        for seed in 0..seeds {
            for e in 0..4 {
                let r = v + seed as f64;
                csv += &format!("{m},{d},{setting},walker_stand,{seed},10,{e},{r}\n");
            }
        }
    }
    std::fs::write(&f, csv).unwrap();
    let out = dir.join("report");
    let o = report_scores(&f, &out, &["--reps", "500", "--no-figures"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let statements = |extra: &[&str]| {
        let root = env!("CARGO_MANIFEST_DIR");
        let o = Command::new("python3")
            .arg(format!("{root}/scripts/table4_statements.py"))
            .arg(&out)
            .args(["--reference", &format!("{root}/results/paper/table4.csv")])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let md = statements(&[]);
    let verdict = |statement: &str, group: &str| -> String {
        md.lines()
            .find(|l| {
                l.starts_with(&format!("| {statement}")) && l.contains(&format!("| {group} |"))
            })
            .unwrap_or_else(|| panic!("no row {statement} {group} in\n{md}"))
            .trim_end_matches(" |")
            .rsplit(" | ")
            .next()
            .unwrap()
            .to_string()
    };
    for (statement, group, want) in [
        ("1.", "walker/dynamics_1x", "holds"),
        ("2.", "walker/dynamics_1x", "holds"),
        ("2.", "walker/dynamics_2x", "reversed"),
        ("3. FB-stack below FB", "walker/dynamics_1x", "reversed"),
        ("3. FB-stack above FB", "walker/dynamics_2x", "holds"),
        ("4.", "walker/dynamics_1x", "reversed"),
        ("4.", "walker/dynamics_2x", "holds"),
        ("5.", "quadruped/dynamics_2x", "holds"),
        (
            "5.",
            "cheetah/dynamics_2x",
            "pending (no FB-M or oracle cells)",
        ),
        (
            "2.",
            "quadruped/dynamics_1x",
            "reversed, whatever the pending comparison gives (FB-M 1 of 3 seeds)",
        ),
        ("4.", "quadruped/dynamics_1x", "pending (FB-M 1 of 3 seeds)"),
    ] {
        assert_eq!(verdict(statement, group), want, "{statement} {group}");
    }
    // the paper's all-task scores stand beside (FB 637 and the oracle 637 on walker at ×1.0)
    assert!(md.contains("| FB 637, oracle 637 |"), "{md}");
    let md = statements(&["--seeds", "4"]);
    assert!(
        md.contains("pending (FB 3 of 4 seeds, oracle 3 of 4 seeds)"),
        "{md}"
    );
}

/// The scale probe's figure: probe cells are the oracle in settings named after the factor changed, so
/// `curves_walker` draws one curve per (method, setting), and with `--reference` every curve figure of the
/// domain draws the paper's oracle (its `none` row) as a dashed line labelled with its value, on a y axis
/// that reaches it (the scores stay below 300; the axis's labels then run past 600). No reference, no line.
#[test]
fn curve_figures_draw_the_published_score_and_one_per_domain_figure() {
    let dir = tmpdir("reference_lines");
    let f = dir.join("scores.csv");
    let mut csv = String::from("method,domain,setting,task,seed,step,episode,return\n");
    for (setting, base) in [("batch", 200.0), ("widths", 150.0)] {
        for seed in 0..2 {
            for (step, gain) in [(0, 0.0), (10, 80.0)] {
                for task in ["walker_stand", "walker_walk"] {
                    for e in 0..3 {
                        let v = base + gain + 10.0 * seed as f64 + e as f64;
                        csv += &format!("mdp,walker,{setting},{task},{seed},{step},{e},{v}\n");
                    }
                }
            }
        }
    }
    std::fs::write(&f, csv).unwrap();
    let reference = dir.join("paper.csv");
    std::fs::write(
        &reference,
        "method,domain,setting,task,mean,std\nmdp,walker,none,overall,637,60\nmdp,walker,none,walker_stand,871,43\nfb,walker,none,overall,500,10\n",
    )
    .unwrap();
    let report = |extra: &[&str], name: &str| {
        let out = dir.join(name);
        let args = [&["--reps", "100", "--curve-reps", "100"], extra].concat();
        let o = report_scores(&f, &out, &args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let out = report(&["--reference", reference.to_str().unwrap()], "with");
    let domain = std::fs::read_to_string(out.join("curves_walker.svg")).unwrap();
    assert!(is_png(&out.join("curves_walker.png")));
    for label in ["mdp / batch", "mdp / widths", "paper: mdp / none (637)"] {
        assert!(domain.contains(label), "curves_walker.svg lacks {label}");
    }
    assert!(!domain.contains("paper: fb"), "fb is not in the figure");
    assert!(top_y_label(&domain) >= 600.0, "the axis reaches the line");
    let one = std::fs::read_to_string(out.join("curves_walker_batch.svg")).unwrap();
    assert!(one.contains("paper: mdp / none (637)"));
    let out = report(&[], "without");
    let plain = std::fs::read_to_string(out.join("curves_walker.svg")).unwrap();
    assert!(plain.contains("mdp / batch") && !plain.contains("paper:"));
    assert!(
        top_y_label(&plain) < 400.0,
        "without a line the axis ends near the scores"
    );
}

/// The largest y-axis label of a plotters SVG (the right-aligned labels, one number per text element).
fn top_y_label(svg: &str) -> f64 {
    svg.split("<text")
        .filter(|t| t.contains("text-anchor=\"end\""))
        .filter_map(|t| {
            t.split('>')
                .nth(1)?
                .split('<')
                .next()?
                .trim()
                .parse::<f64>()
                .ok()
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

/// `scripts/scale_probe_table.py` sets a probe report read at the selected step beside the same read at the
/// last step, with the paper's oracle and each group's cost. Worked out by hand: walker batch, seeds 0 and 1,
/// walker_stand at steps 0, 10, 20 of 10, 300, 100 and 20, 100, 200 → all-task curve 15, 200, 150, so the
/// selected step is 10 (IQM of {300, 100} = 200, bootstrap interval over two runs [100, 300]) and the last
/// 20 (150 [100, 200]); 200 / 637 (the paper's walker oracle) = 0.31; timing.csv's last rows 7,200 s and
/// 10,800 s → median 2.50 CPU-h. A Table 3-mini oracle run (setting none, relabelled table3_mini, no
/// timing.csv) costs its train.csv's 3,600 / 1 + 3,600 / 2 = 5,400 s, marked as that estimate (~1.50).
#[test]
fn the_scale_probe_table_sets_the_selected_and_last_steps_beside_the_paper() {
    let dir = tmpdir("probe_table");
    let probe = dir.join("scale_probe");
    let mini = dir.join("table3_mini");
    let run = |folder: &Path, name: &str, setting: &str, seed: u64, values: [f64; 3]| -> PathBuf {
        let d = folder.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(
            d.join("run.json"),
            serde_json::json!({"method": "mdp", "domain": "walker", "setting": setting, "seed": seed}).to_string(),
        )
        .unwrap();
        let mut eval = String::from("step,task,episode,return\n");
        for (step, v) in [0, 10, 20].into_iter().zip(values) {
            for e in 0..4 {
                eval += &format!("{step},walker_stand,{e},{v}\n");
            }
        }
        std::fs::write(d.join("eval.csv"), eval).unwrap();
        d
    };
    let b0 = run(
        &probe,
        "seed=0__factor=batch",
        "batch",
        0,
        [10.0, 300.0, 100.0],
    );
    let b1 = run(
        &probe,
        "seed=1__factor=batch",
        "batch",
        1,
        [20.0, 100.0, 200.0],
    );
    std::fs::write(
        b0.join("timing.csv"),
        "step,seconds,threads\n0,5.0,1\n20,7200.0,1\n",
    )
    .unwrap();
    std::fs::write(
        b1.join("timing.csv"),
        "step,seconds,threads\n0,5.0,1\n20,10800.0,1\n",
    )
    .unwrap();
    let m = run(&mini, "seed=0__method=mdp", "none", 0, [50.0, 60.0, 40.0]);
    std::fs::write(
        m.join("train.csv"),
        "step,steps_per_s\n3600,1.0\n7200,2.0\n",
    )
    .unwrap();
    let (best, last) = (dir.join("best"), dir.join("last"));
    for (out, rule) in [(&best, "best"), (&last, "last")] {
        let o = fbm_cmd(&[
            "report",
            probe.to_str().unwrap(),
            mini.to_str().unwrap(),
            "--rename",
            "setting@mdp:none=table3_mini",
            "--select",
            rule,
            "--reps",
            "500",
            "--no-figures",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let table = |a: &Path, b: &Path| {
        Command::new("python3")
            .arg(format!(
                "{}/scripts/scale_probe_table.py",
                env!("CARGO_MANIFEST_DIR")
            ))
            .args([a, b, &probe, &mini])
            .output()
            .unwrap()
    };
    let o = table(&best, &last);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<&str> = md.lines().skip(2).collect();
    assert_eq!(
        rows,
        [
            "| walker | table3_mini | 1 | 60.0 (one seed) (10) | 40.0 (one seed) (20) | 637 | 0.09 | ~1.50 |",
            "| walker | batch | 2 | 200.0 [100.0, 300.0] (10) | 150.0 [100.0, 200.0] (20) | 637 | 0.31 | 2.50 |",
        ],
        "{md}"
    );
    // the two reports in the wrong order are refused
    let o = table(&last, &best);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--select best"));
}
