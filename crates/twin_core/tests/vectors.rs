//! Cross-language test vectors: the posterior, inputs and outputs written by
//! `scripts/gen_twin_vectors.py` (numpy f64 and torch f32 evaluations of the same networks).
//! Regenerate with `.venv/bin/python scripts/gen_twin_vectors.py`.

use std::path::PathBuf;

use safetensors::SafeTensors;
use twin_core::{Evaluator, History, Posterior, Real, band, free_run, predict_batch};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

struct Io {
    bytes: Vec<u8>,
}

impl Io {
    fn load() -> Self {
        Self {
            bytes: std::fs::read(data("vectors_io.safetensors")).expect("vector file"),
        }
    }
    fn get(&self, name: &str) -> (Vec<usize>, Vec<f64>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("vector file parses");
        let v = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("vector tensor {name}"));
        let vals = v
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        (v.shape().to_vec(), vals)
    }
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1.0)
}

fn check_outputs<T: Real>(file: &str, key: &str, tol: f64) {
    let p = Posterior::<T>::from_file(data(file)).expect("vector posterior loads");
    let io = Io::load();
    let mut ev = Evaluator::new(&p);
    for (ni, net) in p.spec.networks.iter().enumerate() {
        let (xs, x) = io.get(&format!("{}.x", net.name));
        let (ys, y) = io.get(&format!("{}.{key}", net.name));
        let (t, i) = (xs[0], xs[1]);
        assert_eq!(ys, vec![t, p.k]);
        // Batched path over all steps at once.
        let batch = predict_batch(&p, ni, &x).unwrap();
        for (j, (a, b)) in batch.iter().zip(&y).enumerate() {
            assert!(
                rel_close(*a, *b, tol),
                "{} batch [{j}]: rust {a} vs reference {b}",
                net.name
            );
        }
        // Per-step path, one row at a time (the other networks get their own row t too).
        for step in 0..t {
            let regs: Vec<Vec<f64>> = p
                .spec
                .networks
                .iter()
                .map(|n| {
                    let (s, v) = io.get(&format!("{}.x", n.name));
                    v[step * s[1]..(step + 1) * s[1]].to_vec()
                })
                .collect();
            assert_eq!(regs[ni].len(), i);
            let preds = ev.step(&p, &regs).unwrap();
            for m in 0..p.k {
                let (a, b) = (preds[ni][m], y[step * p.k + m]);
                assert!(
                    rel_close(a, b, tol),
                    "{} step {step} member {m}: rust {a} vs reference {b}",
                    net.name
                );
            }
        }
    }
}

#[test]
fn f64_matches_numpy_within_1e12() {
    check_outputs::<f64>("vectors_posterior_f64.safetensors", "y_f64", 1e-12);
}

#[test]
fn f32_matches_torch_within_1e5() {
    check_outputs::<f32>("vectors_posterior_f32.safetensors", "y_f32", 1e-5);
}

#[test]
fn band_matches_numpy() {
    let p = Posterior::<f64>::from_file(data("vectors_posterior_f64.safetensors")).unwrap();
    let io = Io::load();
    for net in &p.spec.networks {
        let (_, y) = io.get(&format!("{}.y_f64", net.name));
        let (bs, b) = io.get(&format!("{}.band", net.name));
        for t in 0..bs[0] {
            let got = band(
                &y[t * p.k..(t + 1) * p.k],
                &p.spec.band,
                net.noise_std,
                &mut Vec::new(),
            );
            let want = &b[t * 7..(t + 1) * 7];
            let have = [
                got.mean, got.min, got.max, got.q_lo, got.q_hi, got.lower, got.upper,
            ];
            for (h, w) in have.iter().zip(want) {
                assert!(
                    rel_close(*h, *w, 1e-12),
                    "{} step {t}: {have:?} vs {want:?}",
                    net.name
                );
            }
        }
    }
}

#[test]
fn free_run_matches_numpy_rollout() {
    let p = Posterior::<f64>::from_file(data("vectors_posterior_f64.safetensors")).unwrap();
    let io = Io::load();
    let mut hist = History::new(&p.spec);
    let cols: Vec<(String, Vec<f64>)> = hist
        .vars()
        .iter()
        .map(|v| (v.clone(), io.get(&format!("hist.{v}")).1))
        .collect();
    let depth = cols[0].1.len();
    for t in 0..depth {
        hist.push(|name| cols.iter().find(|c| c.0 == name).map(|c| c.1[t]))
            .unwrap();
    }
    assert!(hist.ready());
    let fr = free_run(&p, &hist, 10, None).unwrap();
    for (ni, net) in p.spec.networks.iter().enumerate() {
        let (s, traj) = io.get(&format!("freerun.{}", net.name));
        let (k, h) = (s[0], s[1]);
        for step in 0..h {
            let vals: Vec<f64> = (0..k).map(|m| traj[m * h + step]).collect();
            let want = band(&vals, &p.spec.band, net.noise_std, &mut Vec::new());
            let got = fr.bands[ni][step];
            for (a, b) in [
                (got.mean, want.mean),
                (got.min, want.min),
                (got.max, want.max),
            ] {
                assert!(
                    rel_close(a, b, 1e-12),
                    "{} step {step}: rust {a} vs numpy {b}",
                    net.name
                );
            }
        }
    }
}
