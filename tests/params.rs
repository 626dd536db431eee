//! The parameter documentation is generated from the code: each node's JSON Schema, its
//! parameter file with every default and the README's tables match what `platoon param
//! generate` makes from the parameter structs, and a stale copy is caught.

mod common;

use std::process::Command;

#[test]
fn schemas_default_files_and_readme_tables_match_the_code() {
    let repo = common::repo();
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", repo.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // A copy whose README table and schema are out of date is refused, naming both files.
    let copy = std::env::temp_dir().join(format!("platoon-params-drift-{}", std::process::id()));
    std::fs::remove_dir_all(&copy).ok();
    std::fs::create_dir_all(copy.join("params/schema")).unwrap();
    for entry in std::fs::read_dir(repo.join("params/schema")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, copy.join("params/schema").join(path.file_name().unwrap())).unwrap();
    }
    for entry in std::fs::read_dir(repo.join("params")).unwrap() {
        let path = entry.unwrap().path();
        if path.to_string_lossy().ends_with(".param.yaml") {
            std::fs::copy(&path, copy.join("params").join(path.file_name().unwrap())).unwrap();
        }
    }
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    std::fs::write(copy.join("README.md"), readme.replacen("| `horizon` | `5` |", "| `horizon` | `6` |", 1)).unwrap();
    let schema = copy.join("params/schema/residual_learner_node.schema.json");
    let text = std::fs::read_to_string(&schema).unwrap();
    std::fs::write(&schema, text.replacen("\"maximum\": 100000", "\"maximum\": 99999", 1)).unwrap();
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", copy.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("README.md") && text.contains("residual_learner_node.schema.json"), "{text}");
    assert_eq!(text.lines().count(), 2, "{text}");
    // Generating repairs it.
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--repo", copy.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success());
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", copy.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    std::fs::remove_dir_all(&copy).ok();
}
