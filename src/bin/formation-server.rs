//! `formation-server`: for now, runs the paper's scenarios headless.
//!
//!     formation-server                      run paper-fig10-passage, write out/
//!     formation-server run PRESET [opts]    run any preset
//!     formation-server presets              list the presets
//!
//! Options: --seed N, --duration SECONDS, --every TICKS, --out DIR.

use std::path::PathBuf;
use std::process::ExitCode;

use formation::core::presets;
use formation::core::World;
use formation::headless;

fn usage() -> String {
    let names: Vec<&str> = presets::PRESETS.iter().map(|p| p.name).collect();
    format!(
        "usage: formation-server [run PRESET [--seed N] [--duration SECONDS] [--every TICKS] [--out DIR]] | presets\n\
         presets: {}",
        names.join(", ")
    )
}

struct RunArgs {
    preset: String,
    seed: u64,
    duration: Option<f64>,
    every: u64,
    out: PathBuf,
}

fn parse_run(args: &[String]) -> Result<RunArgs, String> {
    let mut it = args.iter();
    let preset = it.next().ok_or("run: missing PRESET")?.clone();
    let mut r = RunArgs { preset, seed: 1, duration: None, every: 10, out: PathBuf::from("out") };
    while let Some(flag) = it.next() {
        let value = it.next().ok_or_else(|| format!("{flag}: missing value"))?;
        match flag.as_str() {
            "--seed" => r.seed = value.parse().map_err(|_| format!("--seed: not a whole number: {value}"))?,
            "--duration" => {
                let d: f64 = value.parse().map_err(|_| format!("--duration: not a number: {value}"))?;
                if !(d.is_finite() && d > 0.0 && d <= 1.0e7) {
                    return Err(format!("--duration: must be between 0 and 1e7 seconds, got {value}"));
                }
                r.duration = Some(d);
            }
            "--every" => {
                r.every = value.parse().map_err(|_| format!("--every: not a whole number: {value}"))?;
                if r.every == 0 {
                    return Err("--every: must be at least 1".into());
                }
            }
            "--out" => r.out = PathBuf::from(value),
            _ => return Err(format!("unknown option {flag}")),
        }
    }
    Ok(r)
}

fn run(args: RunArgs) -> Result<(), String> {
    let info = presets::info(&args.preset).ok_or_else(|| format!("unknown preset {:?}\n{}", args.preset, usage()))?;
    let spec = presets::spec(info.name, args.seed).expect("listed presets build");
    let mut world = World::new(spec).map_err(|e| format!("{}: {e}", info.name))?;
    let duration = args.duration.unwrap_or(info.duration);
    println!("{}: {}", info.name, info.description);
    println!("{} vehicles, {} obstacles, {duration} s of simulated time at dt = {} s", world.len(), world.obstacles().len(), world.params().dt);
    let report_every = ((duration / 10.0) / world.params().dt).max(1.0) as u64;
    let t = headless::run_and_write(&mut world, info.name, duration, args.every, &args.out, |s| {
        if s.tick % report_every < args.every {
            let c = s.metrics.min_clearance.map_or("-".into(), |c| format!("{c:.2}"));
            println!(
                "  t = {:7.1} s  error max {:7.3}  rms {:7.3}  clearance {:>6}  contacts {}",
                s.time, s.metrics.formation_error_max, s.metrics.formation_error_rms, c, s.metrics.contacts
            );
        }
    })
    .map_err(|e| format!("writing to {}: {e}", args.out.display()))?;
    let m = world.metrics();
    println!("final: formation error max {:.4}, rms {:.4}", m.formation_error_max, m.formation_error_rms);
    println!(
        "       smallest clearance over the run {}, contacts {} (vehicle-obstacle {}, vehicle-vehicle {}), faulted {}",
        t.min_clearance.map_or("none in range".into(), |c| format!("{c:.3}")),
        m.contacts, m.vehicle_obstacle_contacts, m.vehicle_vehicle_contacts, m.faulted
    );
    for name in [format!("{}.csv", info.name), format!("{}-metrics.csv", info.name), format!("{}.svg", info.name)] {
        println!("wrote {}", args.out.join(name).display());
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        None => run(RunArgs { preset: "paper-fig10-passage".into(), seed: 1, duration: None, every: 10, out: PathBuf::from("out") }),
        Some("run") => parse_run(&args[1..]).and_then(run),
        Some("presets") => {
            for p in presets::PRESETS {
                println!("{:32} {:6.0} s  {}", p.name, p.duration, p.description);
            }
            Ok(())
        }
        Some("-h" | "--help" | "help") => {
            println!("{}", usage());
            Ok(())
        }
        Some(other) => Err(format!("unknown command {other:?}\n{}", usage())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
