//! `platoon tune`: a grid and a Latin hypercube over node parameters, ranked the same on any
//! number of threads, with a best parameter file that the nodes, run as ROS 2 processes,
//! turn into exactly the metrics of its row; searches and the paper's table split into
//! shards, as a batch scheduler runs them, merge into the results of one run.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Output};

use common::isolated;

/// `platoon tune` from the repository root, where the space files' paths are relative to.
fn tune(space: &Path, args: &[&str]) -> Output {
    Command::new(common::bin("platoon")).current_dir(common::repo()).arg("tune").arg(space).args(args).output().unwrap()
}

/// The rows of results.csv as maps from column to text (no field here holds a comma).
fn rows(csv: &str) -> Vec<std::collections::HashMap<String, String>> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines.map(|l| header.iter().map(|h| h.to_string()).zip(l.split(',').map(str::to_owned)).collect()).collect()
}

fn f(row: &std::collections::HashMap<String, String>, key: &str) -> f64 {
    row[key].parse().unwrap_or_else(|_| panic!("{key} = {}", row[key]))
}

#[test]
fn a_grid_ranks_the_same_on_any_threads_and_its_best_file_reproduces_its_row_over_dds() {
    let space = common::repo().join("params/tune/mpc_weights.yaml");
    let (a, b) = (common::scratch("tune_grid_a"), common::scratch("tune_grid_b"));
    for (dir, jobs) in [(&a, "2"), (&b, "1")] {
        let out = tune(&space, &["--seeds", "1", "--jobs", jobs, "--out", dir.to_str().unwrap()]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let csv = std::fs::read_to_string(a.join("results.csv")).unwrap();
    assert_eq!(csv, std::fs::read_to_string(b.join("results.csv")).unwrap(), "1 and 2 threads rank alike");
    let rows = rows(&csv);

    // The 3 x 3 grid: position in log steps from 0.03 to 0.3 (the middle is their geometric
    // mean), speed as listed.
    let got: BTreeSet<(String, String)> =
        rows.iter().map(|r| (r["platoon_mpc_node.weights.position"].clone(), r["platoon_mpc_node.weights.speed"].clone())).collect();
    let middle = format!("{:.11e}", (0.03f64 * 0.3).sqrt()).parse::<f64>().unwrap().to_string();
    let want: BTreeSet<(String, String)> =
        ["0.03", middle.as_str(), "0.3"].iter().flat_map(|p| ["0.5", "1.0", "2.0"].map(|s| (p.to_string(), s.to_owned()))).collect();
    assert_eq!(got, want);
    assert_eq!(rows.iter().map(|r| r["configuration"].parse::<usize>().unwrap()).collect::<BTreeSet<_>>(), (1..=9).collect());

    // The objective and constraints of the space, recomputed from the metrics; feasible rows
    // first, each part in ascending objective.
    for r in &rows {
        assert_eq!(f(r, "objective"), f(r, "cae_p") + 10.0 * f(r, "cae_v"), "objective of {r:?}");
        let feasible = f(r, "max_e_p") < 5.0 && r["fallbacks"] == "0";
        assert_eq!(r["feasible"], feasible.to_string(), "{r:?}");
    }
    let key = |r: &std::collections::HashMap<String, String>| (r["feasible"] == "false", f(r, "objective"));
    assert!(rows.windows(2).all(|w| key(&w[0]) <= key(&w[1])), "ranked: {csv}");
    assert_eq!(rows[0]["feasible"], "true", "the grid has a feasible configuration: {csv}");

    // The best file is a ROS 2 parameter file the nodes take as processes over DDS, and they
    // reproduce the row exactly (in-process and DDS runs are bit-identical).
    let best = std::fs::read_to_string(a.join("best.param.yaml")).unwrap();
    assert!(best.contains(&format!("position: {}", rows[0]["platoon_mpc_node.weights.position"])), "{best}");
    assert!(best.contains("Tuned over [0.5, 1.0, 2.0]"), "{best}");
    let file = a.join("best.param.yaml");
    let out =
        isolated(78, &common::bin("platoon"), &["run", "--no-record", "--json", "--params", file.to_str().unwrap(), "--controller", "perl", "--seed", "1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(run["mode"], "dds");
    for k in ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v"] {
        assert_eq!(run[k].as_f64().unwrap(), f(&rows[0], k), "{k}");
    }
}

#[test]
fn a_latin_hypercube_is_reproducible_and_bad_spaces_stop_before_any_run() {
    let dir = common::scratch("tune_lhs");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let lhs = |seed: u32| {
        format!(
            "controller: physics\nsearch: {{method: lhs, budget: 6, seed: {seed}}}\nparameters:\n  platoon_mpc_node.weights.speed: {{min: 0.2, max: 5.0, log: true}}\n  platoon_mpc_node.control_change_cost: [sum_of_squares, square_of_sum]\nobjective: mse_p + mse_v\n"
        )
    };
    let results = |space: &Path, jobs: &str, out: &str| {
        let out_dir = dir.join(out);
        let o = tune(space, &["--jobs", jobs, "--seeds", "2", "--out", out_dir.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out_dir.join("results.csv")).unwrap()
    };
    let space = write("lhs.yaml", &lhs(1));
    let first = results(&space, "2", "a");
    assert_eq!(first, results(&space, "1", "b"));
    let speeds: Vec<f64> = rows(&first).iter().map(|r| f(r, "platoon_mpc_node.weights.speed")).collect();
    // One draw in each of the 6 log strata of [0.2, 5].
    let mut strata: Vec<usize> = speeds.iter().map(|s| ((s / 0.2).ln() / (5.0f64 / 0.2).ln() * 6.0) as usize).collect();
    strata.sort();
    assert_eq!(strata, (0..6).collect::<Vec<_>>(), "{speeds:?}");
    let other = results(&write("lhs2.yaml", &lhs(2)), "2", "c");
    assert_ne!(rows(&other)[0]["platoon_mpc_node.weights.speed"], rows(&first)[0]["platoon_mpc_node.weights.speed"]);

    let refused = |name: &str, text: &str, needles: &[&str]| {
        let out_dir = dir.join(format!("{name}_out"));
        let o = tune(&write(name, text), &["--out", out_dir.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name} accepted");
        for n in needles {
            assert!(err.contains(n), "{name}: `{n}` missing from: {err}");
        }
        assert!(!out_dir.exists(), "{name}: nothing is written before the runs");
    };
    let grid = |parameters: &str| format!("controller: physics\nparameters:\n{parameters}\nobjective: cae_p\n");
    refused("range.yaml", &grid("  platoon_mpc_node.horizon: [5, 1]"), &["range.yaml:3:", "configuration 2", "horizon", "[2, 200]"]);
    refused("unknown.yaml", &grid("  platoon_mpc_node.weights.sped: [1.0]"), &["unknown.yaml:3:", "configuration 1", "weights.sped", "weights.speed"]);
    refused("syntax.yaml", "parameters: [\n", &["syntax.yaml", "line"]);

    // Every configuration runs, none meets the constraint: all results, no best file.
    let out_dir = dir.join("none_out");
    let o = tune(
        &write("none.yaml", &(grid("  platoon_mpc_node.weights.speed: [1.0, 2.0]") + "constraints: [cae_p < 0]\n")),
        &["--out", out_dir.to_str().unwrap()],
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no configuration satisfies the constraints"));
    assert_eq!(rows(&std::fs::read_to_string(out_dir.join("results.csv")).unwrap()).len(), 2);
    assert!(!out_dir.join("best.param.yaml").exists());
}

#[test]
fn the_example_spaces_load() {
    for entry in std::fs::read_dir(common::repo().join("params/tune")).unwrap() {
        let path = entry.unwrap().path();
        let space = platoon::tune::Space::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
        assert!(!space.configurations().unwrap().is_empty(), "{}", path.display());
    }
}

/// A search cut into 3 shards, as 3 machines of a batch scheduler would run it, merges into
/// the results of one run byte for byte; a missing or doubled part is refused.
#[test]
fn three_shards_merged_equal_one_run_byte_for_byte() {
    let space = common::repo().join("params/tune/mpc_weights.yaml");
    let (whole, parts, merged) = (common::scratch("tune_whole"), common::scratch("tune_parts"), common::scratch("tune_merged"));
    let out = tune(&space, &["--seeds", "2", "--out", whole.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for k in 1..=3 {
        let out = tune(&space, &["--seeds", "2", "--shard", &format!("{k}/3"), "--out", parts.to_str().unwrap()]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(!parts.join("results.csv").exists(), "a part ranks nothing by itself");
    }
    let merge = |args: &[&str]| Command::new(common::bin("platoon")).args(["tune", "merge"]).args(args).output().unwrap();
    let out = merge(&[parts.to_str().unwrap(), "--out", merged.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for file in ["results.csv", "table.md", "best.param.yaml"] {
        assert_eq!(std::fs::read(whole.join(file)).unwrap(), std::fs::read(merged.join(file)).unwrap(), "{file}");
    }
    let (one, two) = (parts.join("shard_1_of_3.json"), parts.join("shard_2_of_3.json"));
    let out = merge(&[one.to_str().unwrap(), two.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("shards 3/3 are missing"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = merge(&[parts.to_str().unwrap(), one.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("shard 1/3 is given twice"), "{}", String::from_utf8_lossy(&out.stderr));
    for dir in [whole, parts, merged] {
        std::fs::remove_dir_all(dir).ok();
    }
}

/// The paper's table in 3 shards merges into the table and results.csv of one run, byte for
/// byte (skipped without the paper's trajectories).
#[test]
fn the_paper_table_in_three_shards_merges_into_one_run() {
    let Some(data) = common::reference_data() else { return };
    let (whole, parts, merged) = (common::scratch("table_whole"), common::scratch("table_parts"), common::scratch("table_merged"));
    let platoon = |args: &[&str]| {
        let out = Command::new(common::bin("platoon")).arg("--data").arg(&data).args(args).output().unwrap();
        assert!(out.status.success(), "platoon {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    platoon(&["paper-table", "--seeds", "2", "--out", whole.to_str().unwrap()]);
    for k in 1..=3 {
        platoon(&["paper-table", "--seeds", "2", "--shard", &format!("{k}/3"), "--out", parts.to_str().unwrap()]);
    }
    platoon(&["paper-table", "merge", parts.to_str().unwrap(), "--out", merged.to_str().unwrap()]);
    for file in ["table.md", "results.csv"] {
        assert_eq!(std::fs::read(whole.join(file)).unwrap(), std::fs::read(merged.join(file)).unwrap(), "{file}");
    }
    let out = Command::new(common::bin("platoon")).args(["paper-table", "merge"]).arg(parts.join("paper_shard_2_of_3.json")).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("shards 1/3, 3/3 are missing"), "{}", String::from_utf8_lossy(&out.stderr));
    // A run carried in the file of another shard is refused, whatever it says (before: it
    // replaced the real value, CAE_p 3689 -> 1).
    let second = parts.join("paper_shard_2_of_3.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&second).unwrap()).unwrap();
    v["runs"].as_array_mut().unwrap().push(serde_json::json!([[0, 0, 0], ["1", "1", "1", "1", "1", "1"]]));
    std::fs::write(&second, serde_json::to_string(&v).unwrap()).unwrap();
    let out = Command::new(common::bin("platoon")).args(["paper-table", "merge"]).arg(&parts).output().unwrap();
    assert!(
        !out.status.success() && String::from_utf8_lossy(&out.stderr).contains("run (0, 0, 0) is not part of shard 2/3"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for dir in [whole, parts, merged] {
        std::fs::remove_dir_all(dir).ok();
    }
}

/// Shard files come from other machines: they are read as data. A shard of 0 parts is
/// refused (before: a panic), the objective and the constraints are judged again on the
/// metrics whatever the file says of them (before: an edited objective or `feasible` changed
/// the best), a configuration given twice or outside its shard is refused, and a parameter
/// file the stored space names is named in the error, never shown (before: `base:
/// [/etc/shadow]` printed its first line).
#[test]
fn shard_files_are_read_as_data_from_elsewhere() {
    let dir = common::scratch("tune_tampered");
    let space = dir.join("space.yaml");
    std::fs::write(
        &space,
        "controller: physics\nparameters:\n  platoon_mpc_node.weights.speed: [0.5, 1.0, 2.0, 4.0]\nobjective: cae_p\nconstraints:\n  - fallbacks < 1\n",
    )
    .unwrap();
    let parts = dir.join("parts");
    for k in 1..=2 {
        let out = tune(&space, &["--seeds", "1", "--shard", &format!("{k}/2"), "--out", parts.to_str().unwrap()]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let load = |name: &str| serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(parts.join(name)).unwrap()).unwrap();
    let (original, second) = (load("shard_1_of_2.json"), load("shard_2_of_2.json"));
    let merge_both = |one: &serde_json::Value, two: &serde_json::Value, out: &Path| {
        let tampered = dir.join("tampered");
        std::fs::create_dir_all(&tampered).unwrap();
        std::fs::write(tampered.join("shard_1_of_2.json"), serde_json::to_string(one).unwrap()).unwrap();
        std::fs::write(tampered.join("shard_2_of_2.json"), serde_json::to_string(two).unwrap()).unwrap();
        let result = Command::new(common::bin("platoon")).args(["tune", "merge"]).arg(&tampered).arg("--out").arg(out).output().unwrap();
        std::fs::remove_dir_all(&tampered).unwrap();
        result
    };
    let merge = |one: &serde_json::Value, out: &Path| merge_both(one, &second, out);
    let clean = dir.join("clean");
    assert!(merge(&original, &clean).status.success());
    let refused = |edit: &dyn Fn(&mut serde_json::Value), needle: &str| {
        let mut v = original.clone();
        edit(&mut v);
        let out = merge(&v, &dir.join("refused"));
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(1), "{needle}: {err}");
        assert!(err.contains(needle), "{needle}: {err}");
        err
    };
    refused(&|v| v["shard"]["count"] = 0.into(), "shard 1/0: expected K/N with 1 <= K <= N");
    refused(&|v| v["shard"]["index"] = 3.into(), "shard 3/2: expected K/N with 1 <= K <= N");
    refused(
        &|v| {
            let first = v["entries"][0].clone();
            v["entries"].as_array_mut().unwrap().push(first);
        },
        "configuration 1 is given twice",
    );
    refused(
        &|v| {
            let mut moved = v["entries"][0].clone();
            moved["configuration"] = 1.into();
            v["entries"].as_array_mut().unwrap().push(moved);
        },
        "configuration 2 is not part of shard 1/2",
    );
    // Both parts of a space that names a file of other contents as its base.
    let secret = dir.join("secret.txt");
    std::fs::write(&secret, "SECRET-LINE-42: do not show\n").unwrap();
    let with_base = |v: &serde_json::Value| {
        let mut v = v.clone();
        v["space_text"] = format!("base: [{}]\n{}", secret.display(), v["space_text"].as_str().unwrap()).into();
        v
    };
    let out = merge_both(&with_base(&original), &with_base(&second), &dir.join("secret"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("secret.txt") && !err.contains("SECRET-LINE-42"), "{err}");
    // An objective and a flag edited in the file change nothing: the merged results are the
    // untampered ones, byte for byte.
    let mut edited = original.clone();
    for e in edited["entries"].as_array_mut().unwrap() {
        e["objective"] = "0".into();
        e["feasible"] = false.into();
    }
    let judged = dir.join("judged");
    assert!(merge(&edited, &judged).status.success());
    for file in ["results.csv", "table.md", "best.param.yaml"] {
        assert_eq!(std::fs::read(clean.join(file)).unwrap(), std::fs::read(judged.join(file)).unwrap(), "{file}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
