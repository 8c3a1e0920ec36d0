//! Steady states against the reference table and grid values of PLANT_MODEL.md.

use plant_sim::{Inputs, IntegratorOptions, Plant, PlantParams};

/// Agreement to 3 significant figures, read as a relative error of at most 1e-3.
///
/// Not "equal after rounding to 3 digits": the table's well-3 Q_l (7.40 L/min) is 7.394 by
/// an independent scipy evaluation of the same equations (scripts/plant_reference.py agrees
/// with this crate to 1e-9), a 0.08 % difference that rounds the other way.
fn assert_3sig(what: &str, value: f64, reference: f64) {
    assert!(
        (value / reference - 1.0).abs() <= 1e-3,
        "{what}: {value} does not match {reference} to 3 significant figures"
    );
}

fn q_l_lpm(w_l: f64) -> f64 {
    w_l / PlantParams::default().rho_l_kg_m3 * 60_000.0
}

#[test]
fn rig_point_matches_reference_table() {
    // (m_g kg, m_l kg, P_bi bar, P_rh bar, Q_l L/min, rho_mix kg/m3)
    let table = [
        [4.269e-4, 0.9486, 1.1885, 1.0241, 7.81, 755.0],
        [4.826e-4, 0.9059, 1.1779, 1.0210, 6.53, 721.0],
        [4.440e-4, 0.9360, 1.1869, 1.0246, 7.40, 745.0],
    ];
    let plant = Plant::at_steady_state(
        PlantParams::default(),
        Inputs::rig(),
        1.0,
        IntegratorOptions::default(),
    )
    .unwrap();
    for (i, row) in table.iter().enumerate() {
        let w = plant.well(i);
        let name = |v: &str| format!("well{} {v}", i + 1);
        assert_3sig(&name("m_g"), w.m_g, row[0]);
        assert_3sig(&name("m_l"), w.m_l, row[1]);
        assert_3sig(&name("P_bi"), w.alg.p_bi / 1e5, row[2]);
        assert_3sig(&name("P_rh"), w.alg.p_rh / 1e5, row[3]);
        assert_3sig(&name("Q_l"), q_l_lpm(w.alg.w_l), row[4]);
        assert_3sig(&name("rho_mix"), w.alg.rho_mix, row[5]);
    }
}

#[test]
fn well1_grid_values() {
    // Well-1 parameters on all three wells; (P_pump bar a, v_o, [Q_l at Q_g = 1, 3, 5]).
    let mut params = PlantParams::default();
    params.wells = [params.wells[0]; 3];
    let cases = [
        (1.3, 1.0, [8.46, 9.51, 10.10]),
        (2.5, 0.5, [16.39, 16.48, 16.55]),
    ];
    for (p_pump_bar, v_o, q_l) in cases {
        let inputs = Inputs {
            q_g_slpm: [1.0, 3.0, 5.0],
            p_pump_pa: p_pump_bar * 1e5,
            v_o: [v_o; 3],
        };
        let plant =
            Plant::at_steady_state(params.clone(), inputs, 1.0, IntegratorOptions::default())
                .unwrap();
        for (j, &q) in q_l.iter().enumerate() {
            let got = q_l_lpm(plant.well(j).alg.w_l);
            assert_3sig(
                &format!("Q_l at P_pump {p_pump_bar}, Q_g {}", inputs.q_g_slpm[j]),
                got,
                q,
            );
        }
    }
}

#[test]
fn steady_state_is_a_fixed_point_of_the_integrator() {
    let mut plant = Plant::at_steady_state(
        PlantParams::default(),
        Inputs::rig(),
        1.0,
        IntegratorOptions::default(),
    )
    .unwrap();
    let before: Vec<f64> = (0..3)
        .flat_map(|i| [plant.well(i).m_g, plant.well(i).m_l])
        .collect();
    for _ in 0..100 {
        plant.step(&Inputs::rig()).unwrap();
    }
    for (k, b) in before.iter().enumerate() {
        let w = plant.well(k / 2);
        let a = if k % 2 == 0 { w.m_g } else { w.m_l };
        assert!((a / b - 1.0).abs() < 1e-9, "state {k} drifted: {b} -> {a}");
    }
}
