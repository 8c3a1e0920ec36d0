//! Integrator properties: mass balance over a transient, convergence order, robustness at
//! the edges of the input box.

use plant_sim::model::WellModel;
use plant_sim::{Formulation, Inputs, IntegratorOptions, NewtonOptions, Plant, PlantParams};

fn stepped() -> Inputs {
    Inputs {
        q_g_slpm: [4.0, 1.5, 3.0],
        p_pump_pa: 1.5e5,
        v_o: [0.8, 0.6, 0.5],
    }
}

fn tight(substeps: u32) -> IntegratorOptions {
    IntegratorOptions {
        substeps,
        newton: NewtonOptions {
            tol: 1e-13,
            ..Default::default()
        },
        ..Default::default()
    }
}

#[test]
fn holdup_change_equals_integrated_net_inflow() {
    // A step in every input from the rig's steady state, 20 s at 1 ms steps; the flows
    // are integrated by Simpson's rule on the 1 ms grid, independently of the integrator.
    let params = PlantParams::default();
    let dt = 1e-3;
    let n = 20_000;
    let u = stepped();
    let mut plant = Plant::at_steady_state(params.clone(), Inputs::rig(), dt, tight(1)).unwrap();
    let start: Vec<(f64, f64)> = (0..3)
        .map(|i| (plant.well(i).m_g, plant.well(i).m_l))
        .collect();
    let net = |plant: &Plant, i: usize| {
        let m = WellModel {
            p: &params,
            w: &params.wells[i],
            u: u.well(i),
        };
        let w = plant.well(i);
        let a = m.algebraic(w.m_g, w.m_l);
        [a.w_gin - a.w_gout, a.w_l - a.w_lout]
    };
    let mut integral = [[0.0; 2]; 3];
    for k in 0..=n {
        let weight = if k == 0 || k == n {
            1.0
        } else if k % 2 == 1 {
            4.0
        } else {
            2.0
        };
        for (i, acc) in integral.iter_mut().enumerate() {
            let f = net(&plant, i);
            acc[0] += weight * dt / 3.0 * f[0];
            acc[1] += weight * dt / 3.0 * f[1];
        }
        if k < n {
            plant.step(&u).unwrap();
        }
    }
    for i in 0..3 {
        let w = plant.well(i);
        let d_mg = w.m_g - start[i].0;
        let d_ml = w.m_l - start[i].1;
        // The transient is real: the holdups move by far more than the tolerance.
        assert!(
            d_ml.abs() > 1e-3 && d_mg.abs() > 1e-6,
            "well {i}: {d_mg} {d_ml}"
        );
        assert!(
            (d_mg - integral[i][0]).abs() < 1e-6 * w.m_g,
            "well {} gas: change {d_mg}, net inflow {}",
            i + 1,
            integral[i][0]
        );
        assert!(
            (d_ml - integral[i][1]).abs() < 1e-6 * w.m_l,
            "well {} liquid: change {d_ml}, net inflow {}",
            i + 1,
            integral[i][1]
        );
    }
}

/// State of all wells `t_end` s after the first second of the stepped inputs, with
/// `substeps` steps per 1 s.
///
/// The first second (the fast gas-pressure layer after the input step, tau 0.014-0.08 s)
/// is integrated finely and shared by every run: a fixed step much longer than the layer
/// resolves it only to a step-independent O(tau_fast/tau_slow) accuracy, which would hide
/// the method's order on the slow dynamics that the test is about.
fn run(substeps: u32, t_end: usize) -> Vec<f64> {
    let params = PlantParams::default();
    let mut fine = Plant::at_steady_state(params.clone(), Inputs::rig(), 1.0, tight(512)).unwrap();
    fine.step(&stepped()).unwrap();
    let holdups = std::array::from_fn(|i| (fine.well(i).m_g, fine.well(i).m_l));
    let mut plant = Plant::from_holdups(params, stepped(), holdups, 1.0, tight(substeps)).unwrap();
    for _ in 0..t_end {
        plant.step(&stepped()).unwrap();
    }
    (0..3)
        .flat_map(|i| [plant.well(i).m_g, plant.well(i).m_l])
        .collect()
}

fn max_rel_err(a: &[f64], reference: &[f64]) -> f64 {
    a.iter()
        .zip(reference)
        .map(|(x, r)| (x / r - 1.0).abs())
        .fold(0.0, f64::max)
}

#[test]
fn halving_the_step_reduces_the_error_by_the_method_order() {
    let t_end = 8;
    let reference = run(256, t_end);
    let errs: Vec<f64> = [1, 2, 4]
        .iter()
        .map(|&s| max_rel_err(&run(s, t_end), &reference))
        .collect();
    let orders: Vec<f64> = errs.windows(2).map(|w| (w[0] / w[1]).log2()).collect();
    eprintln!("errors at h = 1, 1/2, 1/4 s: {errs:?}; observed orders {orders:?}");
    // Radau IIA (3 stages) is order 5; allow for the pre-asymptotic range at h = 1 s.
    for o in &orders {
        assert!(*o > 4.0 && *o < 6.5, "observed order {o} (errors {errs:?})");
    }
    assert!(
        errs[0] > 1e-12,
        "errors too small to measure an order: {errs:?}"
    );
}

/// Valve nearly shut, pump near the before-injection pressure, and the pump stepping from
/// the top of the DoE box to its bottom every 50 s (a valve's pressure drop changes sign):
/// `visit(k, plant)` after each of `steps` samples.
fn extreme_cycle(opts: IntegratorOptions, steps: usize, mut visit: impl FnMut(usize, &Plant)) {
    let hi = Inputs {
        q_g_slpm: [1.0, 5.0, 3.0],
        p_pump_pa: 4.0e5,
        v_o: [0.1, 1.0, 0.5],
    };
    let lo = Inputs {
        q_g_slpm: [5.0, 1.0, 1.0],
        p_pump_pa: 1.3e5,
        v_o: [0.1, 1.0, 0.5],
    };
    let mut plant = Plant::at_steady_state(PlantParams::default(), hi, 1.0, opts).unwrap();
    for k in 0..steps {
        plant
            .step(if (k / 50) % 2 == 0 { &lo } else { &hi })
            .unwrap();
        visit(k, &plant);
    }
}

#[test]
fn extreme_inputs_stay_finite() {
    extreme_cycle(IntegratorOptions::default(), 300, |k, plant| {
        for i in 0..3 {
            let w = plant.well(i);
            assert!(
                w.m_g > 0.0 && w.m_l > 0.0 && w.alg.w_l.is_finite(),
                "k {k} well {i}: {w:?}"
            );
        }
    });
}

/// A P_pump step below P_bi closes well 2's reservoir valve, which reopens ~25 ms later as
/// P_bi falls (the bench trajectory's worst sample before the switching refinement).
fn valve_reopening(opts: IntegratorOptions) -> (f64, f64, bool) {
    let before = Inputs {
        q_g_slpm: [1.595, 4.891, 4.56],
        p_pump_pa: 191_460.839,
        v_o: [0.696, 0.99, 0.6],
    };
    let after = Inputs {
        q_g_slpm: [4.289, 2.92, 1.929],
        p_pump_pa: 132_881.584,
        v_o: [0.89, 0.357, 0.913],
    };
    let mut plant = Plant::at_steady_state(PlantParams::default(), before, 1.0, opts).unwrap();
    let w = plant.well(1);
    let closes = w.alg.p_bi > after.p_pump_pa;
    plant.step(&after).unwrap();
    let w = plant.well(1);
    (w.m_g, w.m_l, closes)
}

#[test]
fn a_valve_that_switches_within_a_step_is_resolved_by_the_switch_refinement() {
    let fine = IntegratorOptions {
        substeps: 4096,
        layer_levels: 0,
        switch_levels: 0,
        ..tight(1)
    };
    let (mg_ref, ml_ref, closes) = valve_reopening(fine);
    assert!(closes, "the step must close the reservoir valve");
    let err = |switch_levels: u32| {
        let (mg, ml, _) = valve_reopening(IntegratorOptions {
            switch_levels,
            ..tight(1)
        });
        ((mg / mg_ref - 1.0).abs(), (ml / ml_ref - 1.0).abs())
    };
    let (mg0, ml0) = err(0);
    let (mg12, ml12) = err(12);
    // Without the refinement the switch costs Radau its order (1e-5 in m_g, 2.7e-6 in m_l);
    // with it the one sample is 10x better in both.
    assert!(
        mg0 > 1e-6 && ml0 > 5e-7,
        "the case no longer switches within a step: {mg0:e} {ml0:e}"
    );
    assert!(
        mg12 < mg0 / 10.0 && ml12 < ml0 / 10.0,
        "m_g {mg0:e} -> {mg12:e}, m_l {ml0:e} -> {ml12:e}"
    );
}

/// The bench trajectory's hardest input change (t = 4100 s): well 3's valve opens from
/// 0.40 to 0.83 while P_pump steps up 0.84 bar, and m_g falls by 80 % with tau ~2.5 s.
/// The holdups (m_g, m_l of each well) at each of the 15 samples after it.
fn after_hard_step(opts: IntegratorOptions) -> Vec<f64> {
    let before = Inputs {
        q_g_slpm: [2.377, 2.721, 4.864],
        p_pump_pa: 131_457.583,
        v_o: [0.507, 0.702, 0.400],
    };
    let after = Inputs {
        q_g_slpm: [3.249, 2.035, 1.967],
        p_pump_pa: 215_559.236,
        v_o: [0.310, 0.604, 0.834],
    };
    let mut plant = Plant::at_steady_state(PlantParams::default(), before, 1.0, opts).unwrap();
    (0..15)
        .flat_map(|_| {
            plant.step(&after).unwrap();
            (0..3)
                .flat_map(|i| [plant.well(i).m_g, plant.well(i).m_l])
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn the_graded_restart_resolves_the_transient_after_an_input_step() {
    let reference = after_hard_step(IntegratorOptions {
        substeps: 256,
        layer_levels: 8,
        layer_ratio: 1.1,
        ..tight(1)
    });
    let err = |layer_levels: u32, layer_ratio: f64| {
        max_rel_err(
            &after_hard_step(IntegratorOptions {
                layer_levels,
                layer_ratio,
                ..tight(1)
            }),
            &reference,
        )
    };
    let (e_off, e_2, e_fine) = (err(0, 2.0), err(7, 2.0), err(10, 1.08));
    eprintln!(
        "max rel. error over 15 s: no restart {e_off:e}, L7 r2 {e_2:e}, L10 r1.08 {e_fine:e}"
    );
    // A fixed 1 s step through the transient is far off; the default restart is within the
    // 1e-4 target; the fine one is at the level of scipy's Radau at rtol 1e-8.
    assert!(
        e_off > 1e-4,
        "the case no longer has a hard transient: {e_off:e}"
    );
    assert!(e_2 < 1e-4 && e_2 < e_off / 10.0, "{e_off:e} -> {e_2:e}");
    // (Measured: 1.2e-3, 4.8e-6, 4.6e-9; the reference agrees with a 1024-substep one to
    // 1e-14.)
    assert!(
        e_fine < 1e-8 && e_fine < e_2 / 100.0,
        "{e_2:e} -> {e_fine:e}"
    );
}

#[test]
fn the_state_space_and_dae_formulations_give_the_same_solution() {
    // The same Radau IIA collocation solution either way (the algebraic stage values solve
    // g = 0 in both), so they agree to the Newton tolerance, through the hard transient, a
    // valve that closes and reopens within a step, and the extreme-input cycle.
    let opts = |formulation| IntegratorOptions {
        formulation,
        ..tight(1)
    };
    let (ss, dae) = (opts(Formulation::StateSpace), opts(Formulation::Dae));
    let e_hard = max_rel_err(&after_hard_step(ss), &after_hard_step(dae));
    let (a, b) = (valve_reopening(ss), valve_reopening(dae));
    let e_valve = (a.0 / b.0 - 1.0).abs().max((a.1 / b.1 - 1.0).abs());
    let cycle = |opts: IntegratorOptions| {
        let mut out = Vec::new();
        extreme_cycle(opts, 200, |_, plant| {
            out.extend((0..3).flat_map(|i| [plant.well(i).m_g, plant.well(i).m_l]));
        });
        out
    };
    let e_cycle = max_rel_err(&cycle(ss), &cycle(dae));
    eprintln!("state space vs DAE: hard step {e_hard:e}, valve {e_valve:e}, cycle {e_cycle:e}");
    // Both converge Newton to 1e-13 (scaled); the method's own error here is ~1e-8. In the
    // cycle, where P_pump swings through P_bi every 50 s and a valve nearly shut (v_o 0.1)
    // closes and reopens, the holdups are sensitive to the switching times and the Newton
    // residue grows to a few 1e-10 (measured 1.3e-11, 1.7e-13, 3.1e-10).
    for (case, e, bound) in [
        ("hard step", e_hard, 1e-10),
        ("valve", e_valve, 1e-10),
        ("cycle", e_cycle, 3e-9),
    ] {
        assert!(e < bound, "{case}: {e:e}");
    }
}
