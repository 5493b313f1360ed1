use super::*;

#[test]
fn default_text_is_the_default_config() {
    let parsed: Config = toml::from_str(DEFAULT_TOML).expect("default.toml parses");
    assert_eq!(parsed, Config::default());
    assert!(Config::default().validate().is_empty());
}

/// Every key of the schema appears (and so is documented) in default.toml.
#[test]
fn default_text_lists_every_key() {
    fn walk(schema: &toml::Table, text: &toml::Table, prefix: &str) {
        for (key, value) in schema {
            let path = format!("{prefix}{key}");
            let written = text
                .get(key)
                .unwrap_or_else(|| panic!("{path} missing from default.toml"));
            if let (toml::Value::Table(s), toml::Value::Table(t)) = (value, written) {
                walk(s, t, &format!("{path}."));
            }
        }
    }
    let schema: toml::Table = toml::Table::try_from(Config::default()).unwrap();
    let text: toml::Table = DEFAULT_TOML.parse().unwrap();
    walk(&schema, &text, "");
}

#[test]
fn unknown_key_is_an_error_with_position() {
    let text = "[loop]\ngain = 0.4\ngian = 0.3\n";
    let err = Config::parse(text, "x.toml", &[]).unwrap_err();
    let msg = err.to_string();
    assert!(msg.starts_with("x.toml:3:1:"), "{msg}");
    assert!(msg.contains("gian"), "{msg}");
}

/// A key an earlier pwfc read says what replaced it, in a file and in a --set.
#[test]
fn a_retired_key_names_its_replacement() {
    let e = Config::parse("[realtime]\nhalf_precision_gain = true\n", "old.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("old.toml:2:1:"), "{e}");
    assert!(
        e.contains("realtime.half_precision_gain was renamed")
            && e.contains("realtime.gain_precision = \"f32\", \"f16\" or \"bf16\""),
        "{e}"
    );
    let e = Config::embedded(&["realtime.half_precision_gain=false".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("realtime.gain_precision"), "{e}");
    // Other unknown keys keep serde's message.
    let e = Config::embedded(&["realtime.half_precision=false".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown field `half_precision`"), "{e}");
}

#[test]
fn syntax_error_names_file_line_and_column() {
    let text = "[loop]\ngain = 0.4\nleak = = 0.9\n";
    let err = Config::parse(text, "bad.toml", &[]).unwrap_err();
    match err {
        ConfigError::Syntax {
            source,
            line,
            column,
            ..
        } => {
            assert_eq!(source, "bad.toml");
            assert_eq!(line, 3);
            assert_eq!(column, 8);
        }
        other => panic!("expected a syntax error, got {other}"),
    }
}

#[test]
fn unstable_gain_names_key_value_range_and_reason() {
    let text = "[loop]\ngain = 1.5\nlatency_frames = 2.0\n";
    let err = Config::parse(text, "g.toml", &[]).unwrap_err().to_string();
    assert!(err.contains("loop.gain = 1.5"), "{err}");
    assert!(err.contains("unstable"), "{err}");
    assert!(err.contains("0 < loop.gain < 1.0"), "{err}");
}

#[test]
fn all_problems_are_reported_at_once() {
    let text = "[loop]\nleak = 2.0\n[sim.turbulence]\nr0_m = -1.0\n";
    match Config::parse(text, "p.toml", &[]).unwrap_err() {
        ConfigError::Invalid { problems, .. } => {
            let keys: Vec<_> = problems.iter().map(|p| p.key.as_str()).collect();
            assert!(
                keys.contains(&"loop.leak") && keys.contains(&"sim.turbulence.r0_m"),
                "{keys:?}"
            );
        }
        other => panic!("{other}"),
    }
}

#[test]
fn spot_model_and_band_are_checked() {
    let c = Config::embedded(&["sim.shwfs.spot=gaussian".into()]).unwrap();
    assert_eq!(c.sim.shwfs.spot, SpotModel::Gaussian);
    assert_eq!(
        Config::embedded(&[]).unwrap().sim.shwfs.spot,
        SpotModel::Physical
    );
    let err = Config::parse("[sim.shwfs]\nspot = \"airy\"\n", "s.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("airy") && err.contains("physical"), "{err}");
    let text = "[sim.shwfs]\nband_nm = [900.0, 500.0]\ncharge_diffusion_px = -0.1\n";
    match Config::parse(text, "s.toml", &[]).unwrap_err() {
        ConfigError::Invalid { problems, .. } => {
            let keys: Vec<_> = problems.iter().map(|p| p.key.as_str()).collect();
            assert_eq!(
                keys,
                ["sim.shwfs.band_nm[1]", "sim.shwfs.charge_diffusion_px"],
                "{problems:?}"
            );
        }
        other => panic!("{other}"),
    }
}

#[test]
fn overrides_set_nested_keys_and_bare_words() {
    let c = Config::embedded(&[
        "loop.gain=0.3".into(),
        "sim.mode=bench".into(),
        "sim.turbulence.profile=single".into(),
    ])
    .unwrap();
    assert_eq!(c.r#loop.gain, 0.3);
    assert_eq!(c.sim.mode, SimMode::Bench);
    assert_eq!(c.sim.turbulence.profile, Profile::Single);
    assert!(Config::embedded(&["loop.gian=0.3".into()]).is_err());
    assert!(Config::embedded(&["loop.gain".into()]).is_err());
}

/// Closed forms: with leak 1, delay 1 is stable for g < 2 (root 1 − g), delay 2
/// for g < 1 (z² − z + g: |z|² = g).
#[test]
fn integrator_stability_limits_match_closed_forms() {
    assert!((integrator_gain_limit(1.0, 1.0) - 2.0).abs() < 1e-5);
    assert!((integrator_gain_limit(2.0, 1.0) - 1.0).abs() < 1e-5);
    // Delay 3, leak 1: z³ − z² + g = 0 has its stability limit at g = (√5 − 1)/2.
    assert!((integrator_gain_limit(3.0, 1.0) - 0.618034).abs() < 1e-5);
    // A fractional delay lies between its integer neighbours.
    let g = integrator_gain_limit(1.7, 0.99);
    assert!(g > integrator_gain_limit(2.0, 0.99) && g < integrator_gain_limit(1.0, 0.99));
}

/// `set` at run time: the same validation as the file, the combined
/// stability limit at the new m, and keys fixed at start refused by name.
#[test]
fn run_time_settings_are_validated_like_the_file() {
    let c = Config::default();
    let f = |v: f64| toml::Value::Float(v);
    // g = 1.5 is unstable for the integrator (limit ≈ 1 at latency 2) …
    let e = c.with_setting("loop.gain", f(1.5)).unwrap_err().to_string();
    assert!(e.contains("loop.gain") && e.contains("unstable"), "{e}");
    // … but only the integrator share g·(1−m) is bound: fine at m = 0.6 …
    let c2 = c.with_setting("predictor.mix", f(0.6)).unwrap();
    let c3 = c2.with_setting("loop.gain", f(1.5)).unwrap();
    assert_eq!((c3.r#loop.gain, c3.predictor.mix), (1.5, 0.6));
    // … and going back to m = 0 at that gain is refused again.
    let e = c3
        .with_setting("predictor.mix", f(0.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("loop.gain"), "{e}");
    // An integer for a float key is taken; a string is not.
    assert_eq!(
        c.with_setting("predictor.mix", toml::Value::Integer(1))
            .unwrap()
            .predictor
            .mix,
        1.0
    );
    let e = c
        .with_setting("predictor.mix", toml::Value::String("nan".into()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("takes a float"), "{e}");
    assert!(c.with_setting("predictor.mix", f(f64::NAN)).is_err());
    assert!(c.with_setting("predictor.mix", f(1.5)).is_err());
    let e = c
        .with_setting("loop.latency_frames", f(1.5))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("fixed at start") && e.contains("predictor.mix"),
        "{e}"
    );
    let e = c
        .with_setting("loop.bogus", f(1.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no key loop.bogus"), "{e}");
    let e = c
        .with_setting(
            "predictor.regularisation",
            toml::Value::String("sideways".into()),
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("sideways") || e.contains("variant"), "{e}");
    assert_eq!(c.get("predictor.history"), Some(toml::Value::Integer(10)));
}

/// Turning validation off is refused: no filter goes live unvalidated.
#[test]
fn validation_frames_zero_is_refused() {
    let err = Config::parse("[predictor]\nvalidation_frames = 0\n", "v.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("predictor.validation_frames = 0"), "{err}");
    assert!(err.contains("100 ≤ predictor.validation_frames"), "{err}");
    Config::parse("[predictor]\nvalidation_frames = 100\n", "v.toml", &[]).unwrap();
}

/// One rule for every filter: a score above 1 (worse than the pure delay)
/// only behind predictor.allow_worse_than_delay, in the file, with --set
/// and through a run-time set.
#[test]
fn a_score_above_one_needs_its_flag() {
    let err = Config::parse("[predictor]\nmax_validation_score = 2.0\n", "v.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("predictor.max_validation_score = 2"), "{err}");
    assert!(err.contains("allow_worse_than_delay"), "{err}");
    let ok = Config::parse(
        "[predictor]\nmax_validation_score = 2.0\nallow_worse_than_delay = true\n",
        "v.toml",
        &[],
    )
    .unwrap();
    assert_eq!(ok.predictor.max_validation_score, 2.0);
    Config::embedded(&[
        "predictor.max_validation_score=3".into(),
        "predictor.allow_worse_than_delay=true".into(),
    ])
    .unwrap();
    let running = Config::default();
    assert!(running
        .with_setting("predictor.max_validation_score", toml::Value::Float(1.5))
        .is_err());
    running
        .with_setting("predictor.max_validation_score", toml::Value::Float(0.8))
        .unwrap();
}

#[test]
fn cpu_lists_parse_as_the_kernel_writes_them() {
    assert_eq!(parse_cpu_list("0-3,6"), Some(vec![0, 1, 2, 3, 6]));
    assert_eq!(parse_cpu_list("0"), Some(vec![0]));
    assert_eq!(parse_cpu_list("3-1"), None);
    assert_eq!(parse_cpu_list("x"), None);
}

/// realtime.cpu is checked against the machine's online CPUs: one past the
/// last is refused naming them.
#[test]
fn realtime_cpu_must_be_an_online_cpu() {
    let Some(online) = online_cpus() else { return };
    let past = online.iter().max().unwrap() + 1;
    let err = Config::parse(&format!("[realtime]\ncpu = {past}\n"), "c.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("realtime.cpu = {past}")) && err.contains("online CPU"),
        "{err}"
    );
    let last = online.iter().max().unwrap();
    Config::parse(&format!("[realtime]\ncpu = {last}\n"), "c.toml", &[]).unwrap();
}

/// An error in the file keeps the file's name, line and column when a
/// --set is also given (it was blamed on the --set).
#[test]
fn a_file_error_is_the_files_even_with_an_override() {
    let text = "[loop]\ngain = 0.5\n\n[sim]\nnoise = \"yes\"\n";
    let err = Config::parse(text, "f.toml", &["loop.gain=0.3".to_string()])
        .unwrap_err()
        .to_string();
    assert!(err.starts_with("f.toml:5:"), "{err}");
    assert!(!err.contains("--set"), "{err}");
}

/// A half-million-element value (2 MB of text) is not echoed back whole: the error stays
/// short and says how much it left out.
#[test]
fn huge_values_are_clipped_in_errors() {
    let huge = format!(
        "[sim.turbulence]\nr0_m = [{}]\n",
        vec!["1.0"; 500_000].join(",")
    );
    let err = Config::parse(&huge, "h.toml", &[]).unwrap_err().to_string();
    assert!(err.len() < 2_000, "{} bytes", err.len());
    assert!(err.contains("h.toml:2:"), "{err}");
    let set = format!("sim.turbulence.r0_m=[{}]", vec!["1.0"; 500_000].join(","));
    let err = Config::parse("", "h.toml", &[set]).unwrap_err().to_string();
    assert!(
        err.len() < 2_000 && err.contains("more characters"),
        "{} bytes: {}",
        err.len(),
        &err[..200.min(err.len())]
    );
}

/// Property: the default file damaged anywhere (bytes changed, cut,
/// inserted, lines repeated) gives a configuration or an error that names
/// the file, never a panic; 3 000 damaged files.
#[test]
fn damaged_config_files_never_panic() {
    use pwfc_e2e_tests::damage::{damage, Rng};
    let mut rng = Rng::new(0x853c_49e6_748f_ea9b);
    let alphabet = b"=[]\"'.,#-+e0123456789 \n\tabcxyz_{}";
    for case in 0..3000 {
        let mut b = DEFAULT_TOML.as_bytes().to_vec();
        damage(&mut b, usize::MAX, alphabet, &mut rng);
        let text = String::from_utf8_lossy(&b).into_owned();
        pwfc_e2e_tests::damage::assert_read(
            &format!("case {case}"),
            "v.toml",
            || Config::parse(&text, "v.toml", &[]),
            |cfg| {
                assert!(
                    cfg.validate().is_empty(),
                    "case {case}: parse passed a config validate refuses"
                )
            },
        );
    }
}

/// Every example in deploy/ loads and validates (a profile that rots fails here).
#[test]
fn every_deploy_profile_loads() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            Config::load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            seen += 1;
        }
    }
    assert!(seen >= 4, "{seen} profiles in {}", dir.display());
}

/// Keck-II's grid is the Xinetics' 349 (i² + j² ≤ 112 counted directly);
/// HAKA's profile drives 2 724 of its 60 × 60, within 29.5 pitches, counted
/// here by the same disc test on integer offsets (2i − 59)² + (2j − 59)² ≤ 59².
#[test]
fn geometry_counts_its_actuators() {
    let keck = GeometryConfig::default();
    let direct = (-10i32..=10)
        .flat_map(|j| (-10i32..=10).map(move |i| i * i + j * j))
        .filter(|&r2| r2 <= 112)
        .count();
    assert_eq!(keck.valid_actuators().len(), direct);
    assert_eq!(direct, 349);
    let haka = Config::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/haka.toml"),
        &[],
    )
    .unwrap()
    .sim
    .geometry;
    let direct = (0i64..60)
        .flat_map(|j| (0i64..60).map(move |i| (2 * i - 59).pow(2) + (2 * j - 59).pow(2)))
        .filter(|&r2| r2 <= 59 * 59)
        .count();
    assert_eq!(haka.valid_actuators().len(), direct);
    assert_eq!(direct, 2724);
    // Positions are centred on the grid and one pitch apart.
    let p = haka.actuator_position_m((0, 0));
    assert!((p.0 + 29.5 * 0.1856).abs() < 1e-12 && (p.1 - p.0).abs() < 1e-12);
    // A grid too large for the frame is refused with the key named.
    let err = Config::embedded(&["sim.geometry.subapertures=61".into()]).unwrap_err();
    assert!(
        err.to_string().contains("sim.geometry.subapertures"),
        "{err}"
    );
}

/// Training in modes is open-loop only: asking for it with closed-loop
/// training is an error that names the key and says what to set.
#[test]
fn modes_refuse_closed_loop_training() {
    let err = Config::embedded(&[
        "predictor.modes=10".into(),
        "predictor.compensate_control_law=true".into(),
    ])
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("predictor.modes") && err.contains("compensate_control_law = false"),
        "{err}"
    );
    assert!(Config::embedded(&["predictor.modes=10".into()]).is_ok());
}

/// Both SCHED_FIFO priorities, the loop's and the embedded camera's, take 0
/// (normal scheduling) to 99, and say so past it.
#[test]
fn sched_fifo_priorities_run_0_to_99() {
    for key in ["sched_fifo_priority", "camera_sched_fifo_priority"] {
        let ok = format!("[realtime]\n{key} = 99\n");
        assert!(Config::parse(&ok, "r.toml", &[]).is_ok(), "{key} = 99");
        let bad = format!("[realtime]\n{key} = 100\n");
        let err = Config::parse(&bad, "r.toml", &[]).unwrap_err().to_string();
        assert!(err.contains(&format!("realtime.{key} = 100")), "{err}");
        assert!(err.contains("1 to 99"), "{err}");
    }
    let c = Config::embedded(&["realtime.camera_sched_fifo_priority=70".into()]).unwrap();
    assert_eq!(c.realtime.camera_sched_fifo_priority, 70);
}

/// sim.after_stall reads its three policies and nothing else; the
/// grabber's ring is at most the loop's camera buffer (its frames arrive at
/// once); the retired boolean says what to write instead.
#[test]
fn after_stall_policies_and_the_grabber_ring_are_validated() {
    for (word, policy) in [
        ("burst", crate::AfterStall::Burst),
        ("drop", crate::AfterStall::Drop),
        ("pause", crate::AfterStall::Pause),
    ] {
        let c = Config::embedded(&[format!("sim.after_stall={word}")]).unwrap();
        assert_eq!(c.sim.after_stall, policy);
    }
    assert_eq!(
        Config::embedded(&[]).unwrap().sim.after_stall,
        crate::AfterStall::Burst
    );
    let e = Config::embedded(&["sim.after_stall=skip".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("burst") && e.contains("pause"), "{e}");
    let e = Config::embedded(&[
        "service.camera_buffer_frames=64".into(),
        "sim.grabber_ring_frames=65".into(),
    ])
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("sim.grabber_ring_frames = 65") && e.contains("service.camera_buffer_frames"),
        "{e}"
    );
    // A ring that is not used is not checked.
    assert!(Config::embedded(&[
        "service.camera_buffer_frames=64".into(),
        "sim.grabber_ring_frames=65".into(),
        "sim.after_stall=drop".into(),
    ])
    .is_ok());
    let e = Config::parse("[sim]\ndrop_frames_after_stall = true\n", "old.toml", &[])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sim.drop_frames_after_stall was replaced") && e.contains("\"drop\""),
        "{e}"
    );
}

/// deploy/pwfcd.toml is the default configuration with the deployment's
/// changes, word for word, so the two cannot drift apart: regenerate it with
/// `pwfcd config default --deploy > deploy/pwfcd.toml`.
#[test]
fn the_deployed_config_is_the_default_with_its_changes() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/pwfcd.toml");
    let file = std::fs::read_to_string(&path).unwrap();
    assert!(
        file == deploy_toml(),
        "{} differs from `pwfcd config default --deploy`: regenerate it",
        path.display()
    );
    let deployed = Config::parse(&file, "deploy/pwfcd.toml", &[]).unwrap();
    let mut expected = Config::default();
    expected.control.socket_group = "pwfc-operators".into();
    expected.control.operator_groups = vec!["pwfc-operators".into()];
    assert_eq!(deployed, expected);
}

/// docs/configuration.md holds every key with its default and meaning, as
/// `pwfcd config reference` generates them from the default file's
/// comments; and the generated tables name every key the schema has.
#[test]
fn the_configuration_page_is_generated_from_the_default() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/configuration.md");
    let page = std::fs::read_to_string(&path).unwrap();
    let generated = reference_markdown();
    assert!(
        page.contains(&generated),
        "{} does not hold `pwfcd config reference`: regenerate its tables",
        path.display()
    );
    let table = toml::Table::try_from(Config::default()).unwrap();
    fn keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
        for (k, v) in t {
            match v {
                toml::Value::Table(sub) => keys(sub, &format!("{prefix}{k}."), out),
                _ => out.push(format!("{prefix}{k}")),
            }
        }
    }
    let mut all = Vec::new();
    keys(&table, "", &mut all);
    for k in &all {
        assert!(
            generated.contains(&format!("| `{k}` |")),
            "{k} is not in the reference"
        );
    }
    assert!(all.len() > 100, "{} keys", all.len());
}

/// The worker chooses α by default; an α an operator sets is fixed, and
/// turning the choice back on is one setting.
#[test]
fn an_alpha_given_is_fixed_and_the_choice_comes_back_on_request() {
    let cfg = Config::default();
    assert!(cfg.predictor.choose_alpha);
    let fixed = cfg
        .with_setting("predictor.alpha_relative", toml::Value::Float(1e-4))
        .unwrap();
    assert!(!fixed.predictor.choose_alpha);
    assert_eq!(fixed.predictor.alpha_relative, 1e-4);
    let back = fixed
        .with_setting("predictor.choose_alpha", toml::Value::Boolean(true))
        .unwrap();
    assert!(back.predictor.choose_alpha);
    assert_eq!(back.predictor.alpha_relative, 1e-4);
    // In a file or a --set, the same rule, unless the choice is asked for too.
    let set = |o: &[&str]| {
        Config::embedded(&o.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    };
    assert!(
        !set(&["predictor.alpha_relative=1e-4"])
            .predictor
            .choose_alpha
    );
    assert!(
        set(&[
            "predictor.alpha_relative=1e-4",
            "predictor.choose_alpha=true"
        ])
        .predictor
        .choose_alpha
    );
    let file = Config::parse("[predictor]\nalpha_relative = 1e-4\n", "f.toml", &[]).unwrap();
    assert!(!file.predictor.choose_alpha);
    assert!(
        Config::parse("", "f.toml", &[])
            .unwrap()
            .predictor
            .choose_alpha
    );
}

/// The same rule for the history n: chosen by default, fixed once given.
#[test]
fn a_history_given_is_fixed_and_the_choice_comes_back_on_request() {
    let cfg = Config::default();
    assert!(cfg.predictor.choose_history);
    let fixed = cfg
        .with_setting("predictor.history", toml::Value::Integer(6))
        .unwrap();
    assert!(!fixed.predictor.choose_history);
    assert!(
        fixed.predictor.choose_alpha,
        "a history given leaves α's choice alone"
    );
    let back = fixed
        .with_setting("predictor.choose_history", toml::Value::Boolean(true))
        .unwrap();
    assert!(back.predictor.choose_history);
    assert_eq!(back.predictor.history, 6);
    let set = |o: &[&str]| {
        Config::embedded(&o.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    };
    assert!(!set(&["predictor.history=6"]).predictor.choose_history);
    assert!(
        set(&["predictor.history=6", "predictor.choose_history=true"])
            .predictor
            .choose_history
    );
    let file = Config::parse("[predictor]\nhistory = 6\n", "f.toml", &[]).unwrap();
    assert!(!file.predictor.choose_history);
}

/// The predictor's law (g, m) is chosen by default; a mix given fixes it,
/// by every route, and the choice comes back on request.
#[test]
fn a_mix_given_fixes_the_law_and_the_choice_comes_back_on_request() {
    let cfg = Config::default();
    assert!(cfg.predictor.choose_law);
    let fixed = cfg
        .with_setting("predictor.mix", toml::Value::Float(0.4))
        .unwrap();
    assert!(!fixed.predictor.choose_law);
    assert!(fixed.predictor.choose_alpha && fixed.predictor.choose_history);
    let back = fixed
        .with_setting("predictor.choose_law", toml::Value::Boolean(true))
        .unwrap();
    assert!(back.predictor.choose_law);
    assert_eq!(back.predictor.mix, 0.4);
    let set = |o: &[&str]| {
        Config::embedded(&o.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    };
    assert!(!set(&["predictor.mix=0.4"]).predictor.choose_law);
    assert!(
        set(&["predictor.mix=0.4", "predictor.choose_law=true"])
            .predictor
            .choose_law
    );
    let file = Config::parse("[predictor]\nmix = 0.4\n", "f.toml", &[]).unwrap();
    assert!(!file.predictor.choose_law);
    // loop.gain is the integrator's: giving it leaves the choice alone.
    assert!(set(&["loop.gain=0.6"]).predictor.choose_law);
    // max_gain is checked against its range.
    assert!(Config::embedded(&["predictor.max_gain=1.5".to_string()]).is_err());
}
