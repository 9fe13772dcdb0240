//! Writes one synthetic one-to-many PnP problem (with its ground-truth pose) for the C
//! example: `cargo run --release -p srcloc_capi --example write_problem -- OUT [SEED]`.
//!
//! File layout, little-endian: the 8 bytes `SRCLPRB1`, `u64 N`, `u64 q`, `f64 K[9]`
//! (row-major), `f64 cam_from_world[16]` (the true pose, row-major), `f64 pixels[2 N]`,
//! `f64 candidates[3 N q]` (NaN-padded).

use std::io::Write;

use ransac_core::synthetic::{SyntheticOptions, synthetic_problem};

fn main() {
    if let Err(message) = run() {
        eprintln!("write_problem: {message}");
        std::process::exit(2);
    }
}

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let out = args.next().ok_or("usage: write_problem OUT [SEED]")?;
    let seed = match args.next() {
        Some(s) => s
            .parse()
            .map_err(|_| format!("SEED: not an integer: {s}"))?,
        None => 0,
    };
    let problem = synthetic_problem(&SyntheticOptions {
        seed,
        ..Default::default()
    })
    .map_err(|e| e.to_string())?;
    let mut bytes = b"SRCLPRB1".to_vec();
    bytes.extend((problem.pixels.len() as u64).to_le_bytes());
    bytes.extend((problem.q as u64).to_le_bytes());
    let k = problem.k.transpose(); // nalgebra is column-major: its transpose's order is row-major
    let pose = problem.cam_from_world.to_homogeneous().transpose();
    let values = k
        .iter()
        .chain(pose.iter())
        .chain(problem.pixels.iter().flatten())
        .chain(problem.candidates.iter().flatten());
    for v in values {
        bytes.extend(v.to_le_bytes());
    }
    // Atomic: a temporary file next to the target, then a rename.
    let tmp = format!("{out}.tmp-{}", std::process::id());
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &out)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("{out}: {e}")
    })?;
    println!(
        "{out}: {} pixels x {} candidates, seed {seed}",
        problem.pixels.len(),
        problem.q
    );
    Ok(())
}
