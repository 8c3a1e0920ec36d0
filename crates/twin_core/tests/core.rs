//! Posterior validation errors, regressor building, reduction and hot swap.

use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::{
    Evaluator, History, HotSwap, PhysicalBounds, Posterior, SmokeWindow, Spec, TwinError, free_run,
    predict_batch, random_subset, reduce, reduction_curve, to_safetensors,
};

fn rig_bytes(version: u64, k: usize, seed: u64) -> (Spec, Vec<u8>) {
    let spec = rig_spec(version, 12);
    let p = persistence_posterior::<f64>(&spec, k, seed, 0.05);
    let bytes = to_safetensors(&p, &spec).unwrap();
    (spec, bytes)
}

/// Rewrite one tensor of a safetensors file (name, shape, f64 values).
fn with_tensor(bytes: &[u8], name: &str, shape: Vec<usize>, values: Vec<f64>) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let owned: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            if n == name {
                let d = values.iter().flat_map(|x| x.to_le_bytes()).collect();
                (n, shape.clone(), d)
            } else {
                (n, v.shape().to_vec(), v.data().to_vec())
            }
        })
        .collect();
    let views: Vec<_> = owned
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F64, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, meta.metadata().clone()).unwrap()
}

fn rig_value(var: &str, t: usize) -> f64 {
    let wiggle = (t as f64 * 0.3).sin();
    if var.ends_with("p_rh_bar") {
        1.02 + 2e-3 * wiggle
    } else if var.ends_with("q_l_lpm") {
        7.5 + 0.3 * wiggle
    } else if var == "p_pump_bar" {
        1.3
    } else {
        2.5 + 0.5 * wiggle
    }
}

fn filled_history(spec: &Spec, n: usize) -> History {
    let mut h = History::new(spec);
    for t in 0..n {
        h.push(|v| Some(rig_value(v, t))).unwrap();
    }
    h
}

fn window(spec: &Spec, hist: &History) -> SmokeWindow {
    SmokeWindow {
        rows: (0..spec.networks.len())
            .map(|n| {
                let mut r = Vec::new();
                assert!(hist.regressors_into(n, &mut r));
                r
            })
            .collect(),
        measured: Vec::new(),
    }
}

fn rig_bounds() -> PhysicalBounds {
    let mut b = PhysicalBounds::default();
    for i in 1..=3 {
        b.0.insert(format!("well{i}.q_l_lpm"), (0.0, 30.0));
        b.0.insert(format!("well{i}.p_rh_bar"), (0.9, 1.5));
    }
    b
}

#[test]
fn errors_name_the_tensor_and_shapes() {
    let (_, bytes) = rig_bytes(1, 4, 0);
    assert!(Posterior::<f64>::from_bytes(&bytes).is_ok());

    let bad = with_tensor(
        &bytes,
        "well2.p_rh.w1",
        vec![4, 12, 13],
        vec![0.1; 4 * 12 * 13],
    );
    let e = Posterior::<f64>::from_bytes(&bad).unwrap_err();
    assert_eq!(
        e,
        TwinError::Shape {
            tensor: "well2.p_rh.w1".into(),
            expected: vec![4, 12, 14],
            found: vec![4, 12, 13]
        }
    );
    assert!(e.to_string().contains("well2.p_rh.w1") && e.to_string().contains("[4, 12, 13]"));

    let mut vals = vec![0.1; 4 * 12];
    vals[7] = f64::NAN;
    let e = Posterior::<f64>::from_bytes(&with_tensor(&bytes, "well1.q_l.b1", vec![4, 12], vals))
        .unwrap_err();
    assert!(
        matches!(e, TwinError::NonFinite { ref tensor, index: 7, .. } if tensor == "well1.q_l.b1"),
        "{e}"
    );

    // A K that disagrees between networks.
    let e =
        Posterior::<f64>::from_bytes(&with_tensor(&bytes, "well3.q_l.b2", vec![5], vec![0.0; 5]))
            .unwrap_err();
    assert!(
        e.to_string().contains("well3.q_l.b2") && e.to_string().contains("[4]"),
        "{e}"
    );

    let e = Posterior::<f64>::from_bytes(b"definitely not safetensors").unwrap_err();
    assert!(matches!(e, TwinError::Format(_)), "{e}");
    let e = Posterior::<f64>::from_bytes(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(matches!(e, TwinError::Format(_)), "{e}");
}

#[test]
fn spec_errors_name_the_field() {
    let mut spec = rig_spec(1, 12);
    spec.networks[2].x_std[3] = 0.0;
    let e = Spec::from_json(&spec.to_json()).unwrap_err();
    assert!(
        e.to_string().contains("networks[2] (well2.q_l).x_std"),
        "{e}"
    );
    let mut spec = rig_spec(1, 12);
    spec.networks[0].regressors[0].lags[0] = 0;
    let e = Spec::from_json(&spec.to_json()).unwrap_err();
    assert!(e.to_string().contains("lag 0"), "{e}");
    let mut spec = rig_spec(1, 12);
    spec.networks[1].x_mean.pop();
    let e = Spec::from_json(&spec.to_json()).unwrap_err();
    assert!(
        e.to_string().contains("x_mean") && e.to_string().contains("13 entries"),
        "{e}"
    );
}

#[test]
fn history_builds_lagged_columns_and_rejects_bad_samples() {
    let spec = rig_spec(1, 12);
    let mut h = History::new(&spec);
    assert!(!h.ready());
    for t in 0..5 {
        h.push(|v| Some(t as f64 + if v == "p_pump_bar" { 100.0 } else { 0.0 }))
            .unwrap();
    }
    assert!(h.ready());
    let mut r = Vec::new();
    assert!(h.regressors_into(0, &mut r));
    // q_g lags 1..5 (newest t=4 first), p_pump lags 1..5, q_l lags 1,2, p_rh lags 1,2.
    assert_eq!(
        r,
        vec![
            4., 3., 2., 1., 0., 104., 103., 102., 101., 100., 4., 3., 4., 3.
        ]
    );
    let e = h
        .push(|v| {
            if v == "well2.p_rh_bar" {
                None
            } else {
                Some(1.0)
            }
        })
        .unwrap_err();
    assert!(e.to_string().contains("well2.p_rh_bar"), "{e}");
    let e = h
        .push(|v| {
            Some(if v == "p_pump_bar" {
                f64::INFINITY
            } else {
                1.0
            })
        })
        .unwrap_err();
    assert!(e.to_string().contains("p_pump_bar"), "{e}");
    // The rejected samples changed nothing.
    assert!(h.regressors_into(0, &mut r));
    assert_eq!(r[0], 4.0);
    h.clear();
    assert_eq!(h.missing(), 5);
}

#[test]
fn step_batch_and_single_member_paths_agree_in_f32_and_f64() {
    let spec = rig_spec(1, 60);
    let p64 = persistence_posterior::<f64>(&spec, 50, 3, 0.1);
    let p32 = persistence_posterior::<f32>(&spec, 50, 3, 0.1);
    let hist = filled_history(&spec, 20);
    let w = window(&spec, &hist);
    let mut e64 = Evaluator::new(&p64);
    let mut e32 = Evaluator::new(&p32);
    let s64 = e64.step(&p64, &w.rows).unwrap().to_vec();
    let s32 = e32.step(&p32, &w.rows).unwrap().to_vec();
    for net in 0..6 {
        let b = predict_batch(&p64, net, &w.rows[net]).unwrap();
        for m in 0..50 {
            assert!((b[m] - s64[net][m]).abs() <= 1e-14 * b[m].abs().max(1e-3));
            let rel = (s32[net][m] - s64[net][m]).abs() / s64[net][m].abs();
            assert!(
                rel < 1e-4,
                "net {net} member {m}: f32 {} f64 {}",
                s32[net][m],
                s64[net][m]
            );
        }
    }
    // Persistence posterior: every member near the last measured value.
    let last = rig_value("well1.p_rh_bar", 19);
    let mean = s64[1].iter().sum::<f64>() / 50.0;
    assert!((mean - last).abs() < 0.05, "mean {mean} last {last}");
}

#[test]
fn free_run_holds_inputs_and_rolls_members() {
    let spec = rig_spec(1, 12);
    let p = persistence_posterior::<f64>(&spec, 20, 1, 0.05);
    let hist = filled_history(&spec, 10);
    let fr = free_run(&p, &hist, 60, None).unwrap();
    assert_eq!(fr.bands.len(), 6);
    assert_eq!(fr.bands[0].len(), 60);
    assert!(
        fr.bands
            .iter()
            .flatten()
            .all(|b| b.mean.is_finite() && b.lower <= b.upper)
    );
    // A single member rolled gives a zero-spread band (only the noise term).
    let one = free_run(&p, &hist, 5, Some(&[3])).unwrap();
    assert!(one.bands[0].iter().all(|b| b.min == b.max));
    let short = History::new(&spec);
    assert!(free_run(&p, &short, 5, None).is_err());
}

#[test]
fn reduction_subsets_are_seeded_nested_and_curve_is_sane() {
    let a = random_subset(100, 10, 7).unwrap();
    let b = random_subset(100, 30, 7).unwrap();
    assert_eq!(&b[..10], &a[..]);
    assert_ne!(random_subset(100, 10, 8).unwrap(), a);
    assert!(random_subset(10, 11, 0).is_err());

    let spec = rig_spec(1, 12);
    let p = persistence_posterior::<f64>(&spec, 40, 2, 0.1);
    let r = reduce(&p, 10, 7).unwrap();
    assert_eq!(r.k, 10);
    // Member j of the reduced posterior is member subset[j] of the full one.
    let sub = random_subset(40, 10, 7).unwrap();
    let hist = filled_history(&spec, 10);
    let w = window(&spec, &hist);
    let full = predict_batch(&p, 2, &w.rows[2]).unwrap();
    let red = predict_batch(&r, 2, &w.rows[2]).unwrap();
    for (j, &m) in sub.iter().enumerate() {
        assert_eq!(red[j], full[m]);
    }

    let n = 200;
    let names: Vec<String> = hist.vars().to_vec();
    let cols: Vec<Vec<f64>> = names
        .iter()
        .map(|v| (0..n).map(|t| rig_value(v, t)).collect())
        .collect();
    let data: Vec<(&str, &[f64])> = names
        .iter()
        .map(|s| s.as_str())
        .zip(cols.iter().map(|c| c.as_slice()))
        .collect();
    let curve = reduction_curve(&p, &data, &[40, 20, 5, 1], 7).unwrap();
    assert_eq!(curve.len(), 4);
    for net in 0..6 {
        // Nested subsets: the minmax band can only narrow as K' shrinks.
        for w in curve.windows(2) {
            assert!(w[1].mean_width[net] <= w[0].mean_width[net] + 1e-15);
            assert!(w[1].coverage[net] <= w[0].coverage[net] + 1e-15);
        }
        assert!((0.0..=1.0).contains(&curve[0].coverage[net]));
    }
}

#[test]
fn hot_swap_accepts_newer_and_rejects_bad_pushes() {
    let (spec, v1) = rig_bytes(1, 8, 0);
    let hs = HotSwap::new(Posterior::<f64>::from_bytes(&v1).unwrap());
    let hist = filled_history(&spec, 10);
    let w = window(&spec, &hist);
    let bounds = rig_bounds();

    let (_, v2) = rig_bytes(2, 16, 1);
    assert_eq!(hs.try_swap(&v2, &w, &bounds).unwrap(), 2);
    assert_eq!(hs.load().k, 16);

    // Older and equal versions.
    let e = hs.try_swap(&v1, &w, &bounds).unwrap_err();
    assert_eq!(
        e,
        TwinError::StaleVersion {
            serving: 2,
            pushed: 1
        }
    );
    assert!(hs.try_swap(&v2, &w, &bounds).is_err());

    // Different spec: a regressor variable renamed.
    let mut other = rig_spec(3, 12);
    other.networks[0].regressors[0].var = "well1.q_l_lpm".into();
    let p = persistence_posterior::<f64>(&other, 8, 0, 0.05);
    let e = hs
        .try_swap(&to_safetensors(&p, &other).unwrap(), &w, &bounds)
        .unwrap_err();
    assert!(
        matches!(e, TwinError::SpecMismatch { ref field, .. } if field == "well1.q_l.regressors"),
        "{e}"
    );

    // Finite but absurd weights: the smoke prediction leaves the physical bounds.
    let (_, v3) = rig_bytes(3, 8, 0);
    let huge = with_tensor(&v3, "well1.p_rh.b2", vec![8], vec![1e6; 8]);
    let e = hs.try_swap(&huge, &w, &bounds).unwrap_err();
    assert!(
        matches!(e, TwinError::Smoke { ref network, .. } if network == "well1.p_rh"),
        "{e}"
    );

    // Garbage.
    assert!(matches!(
        hs.try_swap(b"\x00\x01garbage", &w, &bounds),
        Err(TwinError::Format(_))
    ));
    assert_eq!(hs.version(), 2);
    assert_eq!(hs.try_swap(&v3, &w, &bounds).unwrap(), 3);
}

#[test]
fn mean_network_is_the_weight_average() {
    let spec = rig_spec(1, 12);
    let p = persistence_posterior::<f64>(&spec, 5, 9, 0.2);
    let m = p.mean_network();
    assert_eq!(m.k, 1);
    for l in 0..2 {
        let (wm, bm) = m.member_layer(4, l, 0);
        let mut wa = vec![0.0; wm.len()];
        let mut ba = vec![0.0; bm.len()];
        for k in 0..5 {
            let (w, b) = p.member_layer(4, l, k);
            wa.iter_mut().zip(&w).for_each(|(a, x)| *a += x / 5.0);
            ba.iter_mut().zip(&b).for_each(|(a, x)| *a += x / 5.0);
        }
        for (a, b) in wm.iter().zip(&wa).chain(bm.iter().zip(&ba)) {
            assert!((a - b).abs() < 1e-15);
        }
    }
}

#[test]
fn round_trip_through_safetensors_keeps_weights() {
    let (spec, bytes) = rig_bytes(4, 6, 5);
    let p = Posterior::<f64>::from_bytes(&bytes).unwrap();
    assert_eq!(p.spec, spec);
    let again = Posterior::<f64>::from_bytes(&to_safetensors(&p, &p.spec).unwrap()).unwrap();
    for net in 0..6 {
        for l in 0..2 {
            for k in 0..6 {
                assert_eq!(p.member_layer(net, l, k), again.member_layer(net, l, k));
            }
        }
    }
}

#[test]
fn a_push_far_wider_than_the_measured_noise_and_the_serving_band_is_refused() {
    // Issue #31: a trainer that calibrated its noise term on data unlike the plant's pushes a
    // band tens of times the sensor noise; the twin refuses it and the old one keeps serving.
    let bytes = |version: u64, scale: f64| {
        let mut spec = rig_spec(version, 12);
        for n in &mut spec.networks {
            n.noise_std *= scale;
        }
        let p = persistence_posterior::<f64>(&spec, 8, 0, 0.05);
        (spec.clone(), to_safetensors(&p, &spec).unwrap())
    };
    let (spec, v1) = bytes(1, 1.0);
    let hs = HotSwap::new(Posterior::<f64>::from_bytes(&v1).unwrap()).with_band_limit(40.0);
    let hist = filled_history(&spec, 10);
    let mut w = window(&spec, &hist);
    let serving = Posterior::<f64>::from_bytes(&v1).unwrap();
    let width = |p: &Posterior<f64>, net: usize| {
        let preds = predict_batch(p, net, &w.rows[net]).unwrap();
        let b = twin_core::band(
            &preds,
            &p.spec.band,
            p.spec.networks[net].noise_std,
            &mut vec![],
        );
        b.upper - b.lower
    };
    // Measured readings whose noise sd is a 30th of the serving band's width.
    let w0 = width(&serving, 0);
    let sd = w0 / 30.0;
    // Alternating +-a: every |difference| is 2a, so the estimate is 1.4826 x 2a / sqrt 2.
    let a = sd * std::f64::consts::SQRT_2 / (2.0 * 1.4826);
    w.measured = (0..spec.networks.len())
        .map(|_| (0..200).map(|i| if i % 2 == 0 { a } else { -a }).collect())
        .collect();
    assert!((twin_core::band::noise_sd(&w.measured[0]) - sd).abs() / sd < 1e-9);
    let bounds = rig_bounds();
    // Ten times the serving noise term: about 300 sds wide and far wider than the serving band.
    let (_, wide) = bytes(2, 10.0);
    let e = hs.try_swap(&wide, &w, &bounds).unwrap_err();
    assert!(
        matches!(e, TwinError::BandTooWide { ref network, ref problem } if network == "well1.q_l" && problem.contains("far wider than the data justify")),
        "{e}"
    );
    assert_eq!(hs.version(), 1, "the old posterior keeps serving");
    // Without measurements, or with the limit off, nothing is judged by width.
    let no_meas = SmokeWindow {
        measured: Vec::new(),
        ..w.clone()
    };
    let off = HotSwap::new(Posterior::<f64>::from_bytes(&v1).unwrap());
    assert_eq!(off.try_swap(&wide, &w, &bounds).unwrap(), 2);
    // The same band as serving passes however many noise sds it spans; so does one a little
    // wider.
    let (_, same) = bytes(2, 1.0);
    assert_eq!(hs.try_swap(&same, &w, &bounds).unwrap(), 2);
    let (_, a_bit) = bytes(3, 1.5);
    assert_eq!(hs.try_swap(&a_bit, &w, &bounds).unwrap(), 3);
    let (_, wide4) = bytes(4, 10.0);
    assert_eq!(hs.try_swap(&wide4, &no_meas, &bounds).unwrap(), 4);
}
