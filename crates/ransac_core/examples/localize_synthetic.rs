//! Localizes synthetic queries with the one-to-many PnP-RANSAC and prints the error to the
//! ground truth: `cargo run --release -p ransac_core --example localize_synthetic [N]`.
//!
//! Each query is a camera in the [`ransac_core::synthetic`] room: 4800 grid pixels, each
//! with the q = 10 candidate points of a leaf, 30 % of them of the right leaf.

use nalgebra::Isometry3;
use ransac_core::synthetic::{SyntheticOptions, synthetic_problem};
use ransac_core::{RansacError, RansacOptions, ransac};

fn centre_and_angle_errors(found: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let centre = |p: &Isometry3<f64>| p.inverse().translation.vector;
    (
        (centre(found) - centre(truth)).norm(),
        found.rotation.angle_to(&truth.rotation).to_degrees(),
    )
}

fn main() -> Result<(), RansacError> {
    let queries: u64 = match std::env::args().nth(1) {
        Some(n) => n
            .parse()
            .map_err(|_| RansacError::invalid("N", "not an integer"))?,
        None => 5,
    };
    println!("seed  found  centre_cm  angle_deg  inliers  ms");
    for seed in 0..queries {
        let problem = synthetic_problem(&SyntheticOptions {
            seed,
            ..Default::default()
        })?;
        let estimate = ransac(
            &problem.correspondences()?,
            &problem.intrinsics(),
            &RansacOptions::default(),
        )?;
        match estimate.cam_from_world {
            Some(pose) => {
                let (dc, dr) = centre_and_angle_errors(&pose, &problem.cam_from_world);
                println!(
                    "{seed:4}  yes    {:9.2}  {dr:9.3}  {:7}  {:.1}",
                    dc * 100.0,
                    estimate.n_inliers,
                    estimate.stats.time_ms
                );
            }
            None => println!("{seed:4}  no"),
        }
    }
    Ok(())
}
