//! The models beyond the paper (links, sensors, wheels, failures) are off
//! by default, and off they change no bit: these fingerprints of the
//! presets' runs were taken before the models existed.

use formation_core::{presets, World};

/// An FNV-1a hash of every vehicle's state and the leader's position at
/// every 50th of `steps` steps.
fn fingerprint(name: &str, steps: u64) -> u64 {
    let mut world = World::new(presets::spec(name, 5).unwrap()).unwrap();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: f64| {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for t in 1..=steps {
        world.step();
        if t % 50 == 0 {
            for v in world.vehicles().iter() {
                for x in [v.x, v.y, v.theta, v.speed, v.omega] {
                    eat(x);
                }
            }
            let q = world.leader_position();
            eat(q.x);
            eat(q.y);
        }
    }
    h
}

#[test]
fn with_every_model_off_the_presets_run_to_the_bits_they_always_did() {
    let got: Vec<(&str, u64)> = ["paper-fig8b-triangle", "paper-fig10-passage", "apart-crossing"]
        .into_iter()
        .map(|n| (n, fingerprint(n, 1500)))
        .collect();
    if std::env::var_os("FORMATION_PRINT_FINGERPRINTS").is_some() {
        eprintln!("{got:x?}");
    }
    assert_eq!(got, RECORDED);
}

const RECORDED: [(&str, u64); 3] = [
    ("paper-fig8b-triangle", 0xa423_4343_2758_0a32),
    ("paper-fig10-passage", 0x4cae_95b8_ca7e_31b2),
    ("apart-crossing", 0x8afa_c479_9e58_c0b1),
];
