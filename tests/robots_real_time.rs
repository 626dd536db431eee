//! Section 5's disturbed 3-robot platoon over DDS and TCP in real time: the offset-free
//! correction has lower speed and position MSE than PERL for every robot. A test binary of
//! its own, so that no other test shares the cores with its real-time loops: most of the
//! position MSE is the ramp-up at the start, where a delayed step costs the most.

mod common;

use serde_json::Value;

#[test]
fn over_dds_and_tcp_in_real_time_offset_free_tracks_every_robot_better_than_perl() {
    // The disturbed platoon, 10 laps (237 s of real time): both runs at once, each in its
    // own network namespace and domain.
    let repo = common::repo();
    let (params, emulator) = (repo.join("params/robots_platoon.yaml"), repo.join("params/emulator/ring_3_robots_disturbed.yaml"));
    let run = |domain: u16, controller: &'static str| {
        let (params, emulator) = (params.clone(), emulator.clone());
        std::thread::spawn(move || {
            let args = [
                "run",
                "--no-record",
                "--plant",
                "robots",
                "--json",
                "--controller",
                controller,
                "--params",
                params.to_str().unwrap(),
                "--emulator",
                emulator.to_str().unwrap(),
            ];
            let out = common::isolated(domain, &common::bin("platoon"), &args);
            assert!(out.status.success(), "{controller}: {}", String::from_utf8_lossy(&out.stderr));
            serde_json::from_slice::<Value>(&out.stdout).unwrap()
        })
    };
    let (perl, offset_free) = (run(83, "perl"), run(84, "offset_free"));
    let (perl, offset_free) = (perl.join().unwrap(), offset_free.join().unwrap());
    let mse = |v: &Value| -> Vec<(f64, f64)> {
        v["per_vehicle"].as_array().unwrap().iter().map(|r| (r["mse_v"].as_f64().unwrap(), r["mse_p"].as_f64().unwrap())).collect()
    };
    for run in [&perl, &offset_free] {
        assert_eq!(run["sim_diagnostics"]["commands_applied"], "2955", "every command applied: {}", run["sim_diagnostics"]);
    }
    let (p, o) = (mse(&perl), mse(&offset_free));
    assert_eq!(p.len(), 3);
    for i in 0..3 {
        assert!(o[i].0 < p[i].0 && o[i].1 < p[i].1, "robot {}: offset_free {:?}, perl {:?}", i + 1, o[i], p[i]);
    }
}
