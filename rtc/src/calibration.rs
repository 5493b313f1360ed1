//! Start-up calibration: dark, reference slopes, the interaction matrix from
//! push-pull pokes of every actuator and of the tip/tilt mirror, and the
//! control matrix by a truncated pseudo-inverse (faer SVD, f64).

use crate::centroid::Centroider;
use config::{Config, Pokes};
use faer::Mat;
use protocol::hardware::{AoHardware, CameraDescription, HardwareError, LightSource};
use protocol::{CameraFrame, MirrorCommand};

#[derive(Clone)]
pub struct Calibration {
    /// The camera calibrated through (its size, saturation, rate, whether a
    /// tip/tilt mirror exists, lock-step), as the hardware described it.
    pub camera: CameraDescription,
    pub centroider: Centroider,
    pub reference_slopes_px: Vec<f32>,
    /// ∂slopes/∂command, pixels per nm (2N × M).
    pub interaction: Mat<f64>,
    /// Control matrix R: residual (nm, piston and tip/tilt removed) = R · (s − s_ref); M × 2N, row-major.
    pub reconstructor: Vec<f32>,
    /// Tip/tilt residual (nm/m) = T · mean slopes (px).
    pub tt_reconstructor: [[f32; 2]; 2],
    /// Singular values of the interaction matrix (mean slopes removed), largest first.
    pub singular_values: Vec<f64>,
    /// The actuator shapes the loop controls (M × k), one per kept singular value.
    pub controlled_modes: Mat<f64>,
    /// Actuators slaved to their neighbours.
    pub slaved: Vec<usize>,
    pub stroke_nm: f32,
    pub tt_stroke_nm_per_m: f32,
    /// The noise of each interaction-matrix entry as calibration estimated it,
    /// px per nm (RMS; NaN where the matrix was not measured here): from
    /// what push and pull leave of the reference when added, which holds
    /// their noise and none of the response.
    pub interaction_noise_px_per_nm: f64,
}

/// Projector that removes piston and tip/tilt from actuator vectors (with
/// a tip/tilt mirror, which takes the tilt), or piston alone (without one:
/// the DM corrects tip/tilt too).
pub fn piston_tilt_projector(positions: &[(f64, f64)], tip_tilt_mirror: bool) -> Mat<f64> {
    let m = positions.len();
    let z = Mat::<f64>::from_fn(m, if tip_tilt_mirror { 3 } else { 1 }, |i, k| match k {
        0 => 1.0,
        1 => positions[i].0,
        _ => positions[i].1,
    });
    let ztz = z.transpose() * &z;
    let inv = faer::linalg::solvers::DenseSolveCore::inverse(
        &ztz.llt(faer::Side::Lower).expect("piston/tilt Gram matrix"),
    );
    let mut p = Mat::<f64>::identity(m, m);
    p -= &z * &inv * z.transpose();
    p
}

impl Calibration {
    pub fn measure(hw: &mut dyn AoHardware, cfg: &Config) -> Result<Calibration, HardwareError> {
        let geometry = hw.geometry();
        let m = geometry.actuator_positions_m.len();
        if m == 0 {
            return Err(HardwareError("the hardware announced no actuators".into()));
        }
        let camera = geometry.camera;
        let mut centroider = Centroider::new(
            &geometry.subaperture_origins,
            geometry.pixels_per_subaperture,
            cfg.r#loop.centroid_threshold_adu as f32,
            camera.width,
        );
        let n = centroider.subapertures();
        let mut frame = CameraFrame::new_boxed_sized(camera.width, camera.height);
        let rc = &cfg.reconstructor;
        let mut command = MirrorCommand::flat(m);
        // Commands carry the counter of the frame they follow, as the pipeline's do,
        // so the hardware applies them after its latency.
        let send = |hw: &mut dyn AoHardware, c: &mut MirrorCommand, after: &CameraFrame| {
            c.frame_counter = after.frame_counter;
            hw.apply_command(c)
        };

        hw.set_light_source(LightSource::Dark);
        for _ in 0..hw.settle_frames() {
            hw.read_frame(&mut frame)?;
        }
        for _ in 0..rc.dark_frames {
            hw.read_frame(&mut frame)?;
            centroider.add_dark(&frame);
        }
        centroider.finish_dark(rc.dark_frames);

        // Frames and commands must stay in step: send one command per frame read.
        hw.set_light_source(LightSource::Flat);
        let mut reference = vec![0.0f64; 2 * n];
        let settle_and_average = |hw: &mut dyn AoHardware,
                                  c: &mut MirrorCommand,
                                  frame: &mut CameraFrame,
                                  out: &mut [f64]|
         -> Result<(), HardwareError> {
            // Read a frame, then send the command after it, every frame: the
            // first settle_frames frames still show the previous command.
            let total = hw.settle_frames() as u32 + rc.frames_per_poke;
            let mut s = vec![0.0f32; out.len()];
            out.fill(0.0);
            for k in 0..total {
                hw.read_frame(frame)?;
                if k >= hw.settle_frames() as u32 {
                    centroider.centroids(frame, &mut s);
                    for (o, v) in out.iter_mut().zip(&s) {
                        *o += *v as f64 / rc.frames_per_poke as f64;
                    }
                }
                send(hw, c, frame)?;
            }
            Ok(())
        };
        settle_and_average(hw, &mut command, &mut frame, &mut reference)?;

        let poke = rc.poke_nm;
        let mut interaction = Mat::<f64>::zeros(2 * n, m);
        let (mut plus, mut minus) = (vec![0.0; 2 * n], vec![0.0; 2 * n]);
        let patterns = match rc.pokes {
            Pokes::Single => m,
            Pokes::Hadamard => m.next_power_of_two(),
        };
        let progress = Progress::new(patterns);
        // Σ over pokes and slopes of ((push + pull)/2 − reference)²: the
        // response cancels, the noise stays (1.5× a response's, in variance:
        // both averages and the reference's).
        let mut sum_residual_sq = 0.0f64;
        // y[i · P + p]: slope i's response to pattern p (push − pull, per nm).
        let mut y = vec![0.0f64; 2 * n * patterns];
        for p in 0..patterns {
            progress.at(p);
            match rc.pokes {
                Pokes::Single => {
                    command.actuators_nm.fill(0.0);
                    command.actuators_nm[p] = poke as f32;
                }
                Pokes::Hadamard => {
                    for (a, c) in command.actuators_nm.iter_mut().enumerate() {
                        *c = (hadamard_sign(a, p) * poke) as f32;
                    }
                }
            }
            settle_and_average(hw, &mut command, &mut frame, &mut plus)?;
            for c in command.actuators_nm.iter_mut() {
                *c = -*c;
            }
            settle_and_average(hw, &mut command, &mut frame, &mut minus)?;
            for i in 0..2 * n {
                sum_residual_sq += ((plus[i] + minus[i]) / 2.0 - reference[i]).powi(2);
                y[i * patterns + p] = (plus[i] - minus[i]) / (2.0 * poke);
            }
        }
        for i in 0..2 * n {
            let row = &mut y[i * patterns..(i + 1) * patterns];
            // Single pokes: pattern a is actuator a. Hadamard: y_i[p] =
            // Σ_a IM[i][a]·H[a][p] and H·H = P·I, so IM[i][a] = (H·y_i)[a] / P.
            let scale = match rc.pokes {
                Pokes::Single => 1.0,
                Pokes::Hadamard => {
                    walsh_hadamard(row);
                    1.0 / patterns as f64
                }
            };
            for a in 0..m {
                interaction[(i, a)] = row[a] * scale;
            }
        }
        command.actuators_nm.fill(0.0);

        // Tip/tilt mirror: response of the mean slopes (without one, the
        // DM's pokes above measured tip/tilt too).
        let tt_poke = poke / actuator_pitch(&geometry.actuator_positions_m);
        let mut tt_im = [[0.0f64; 2]; 2];
        for axis in (0..2).filter(|_| camera.tip_tilt_mirror) {
            command.tip_tilt_nm_per_m = [0.0; 2];
            command.tip_tilt_nm_per_m[axis] = tt_poke as f32;
            settle_and_average(hw, &mut command, &mut frame, &mut plus)?;
            command.tip_tilt_nm_per_m[axis] = -tt_poke as f32;
            settle_and_average(hw, &mut command, &mut frame, &mut minus)?;
            for (k, row) in tt_im.iter_mut().enumerate() {
                let mean = |v: &[f64]| v[k * n..(k + 1) * n].iter().sum::<f64>() / n as f64;
                row[axis] = (mean(&plus) - mean(&minus)) / (2.0 * tt_poke);
            }
        }
        command.tip_tilt_nm_per_m = [0.0; 2];
        send(hw, &mut command, &frame)?;
        hw.set_light_source(LightSource::Science);

        let det = tt_im[0][0] * tt_im[1][1] - tt_im[0][1] * tt_im[1][0];
        if camera.tip_tilt_mirror && (det.is_nan() || det.abs() <= 1e-30) {
            return Err(HardwareError("the tip/tilt mirror does not move the spots: check the tip/tilt mirror and the light source (or announce none: HardwareGeometry.flags without 1, and the DM corrects tip/tilt)".into()));
        }
        // residual = −(TT IM)⁻¹ · mean slopes; without a mirror, none.
        let tt_reconstructor = if camera.tip_tilt_mirror {
            [
                [(-tt_im[1][1] / det) as f32, (tt_im[0][1] / det) as f32],
                [(tt_im[1][0] / det) as f32, (-tt_im[0][0] / det) as f32],
            ]
        } else {
            [[0.0; 2]; 2]
        };
        // A response (push − pull)/2 has a third of the sum residual's
        // variance; an entry is one response over the poke (single pokes) or
        // the mean of P of them (Hadamard).
        let residual_var = sum_residual_sq / (patterns * 2 * n) as f64;
        let averaged = match rc.pokes {
            Pokes::Single => 1.0,
            Pokes::Hadamard => patterns as f64,
        };
        let noise = (residual_var / 3.0 / (poke * poke) / averaged).sqrt();
        let mut cal = Self::from_interaction(
            centroider,
            reference.iter().map(|&v| v as f32).collect(),
            interaction,
            tt_reconstructor,
            &geometry.actuator_positions_m,
            camera,
            rc.svd_cutoff,
            rc.slave_threshold,
            geometry.stroke_nm,
            geometry.tt_stroke_nm_per_m,
        )?;
        cal.interaction_noise_px_per_nm = noise;
        cal.judge_noise(rc.pokes);
        Ok(cal)
    }

    /// Log the interaction matrix's signal against its estimated noise;
    /// warn, saying what to change, where the noise rivals the signal.
    fn judge_noise(&self, pokes: Pokes) {
        let im = &self.interaction;
        let median = median_of(column_norms(im));
        let noise = self.interaction_noise_px_per_nm * (im.nrows() as f64).sqrt();
        let snr = median / noise;
        if snr < 3.0 {
            tracing::warn!(
                column_snr = format!("{snr:.1}"),
                "the interaction matrix is mostly noise: the median actuator's column is {snr:.1}× its noise; {}",
                match pokes {
                    Pokes::Single => "set reconstructor.pokes = \"hadamard\" (every actuator in every pattern) or raise reconstructor.frames_per_poke",
                    Pokes::Hadamard => "raise reconstructor.frames_per_poke or reconstructor.poke_nm, or use a brighter calibration source",
                }
            );
        } else {
            tracing::info!(
                column_snr = format!("{snr:.1}"),
                "interaction matrix: the median actuator's column is {snr:.1}× its noise"
            );
        }
    }

    /// Build the control matrix R = −Π_act · S · pinv_k(Π_s · IM · Π_act · S) · Π_s,
    /// where Π_s removes the mean slope per axis (tip/tilt goes to its own
    /// mirror; without the camera's `tip_tilt_mirror` Π_s is the identity), S maps the
    /// controlled actuators onto all 349 (a slaved actuator follows the mean
    /// of its controlled neighbours), Π_act removes piston and tip/tilt from
    /// the command (piston alone without the mirror: the DM takes the tilt),
    /// and pinv_k drops singular values below `cutoff` × the largest.
    #[allow(clippy::too_many_arguments)]
    pub fn from_interaction(
        centroider: Centroider,
        reference_slopes_px: Vec<f32>,
        interaction: Mat<f64>,
        tt_reconstructor: [[f32; 2]; 2],
        positions: &[(f64, f64)],
        camera: CameraDescription,
        cutoff: f64,
        slave_threshold: f64,
        stroke_nm: f32,
        tt_stroke_nm_per_m: f32,
    ) -> Result<Calibration, HardwareError> {
        let (rows, m) = (interaction.nrows(), interaction.ncols());
        let n = rows / 2;
        let tip_tilt_mirror = camera.tip_tilt_mirror;
        let mut pis = Mat::<f64>::identity(rows, rows);
        for axis in (0..2).filter(|_| tip_tilt_mirror) {
            for i in 0..n {
                for j in 0..n {
                    pis[(axis * n + i, axis * n + j)] -= 1.0 / n as f64;
                }
            }
        }
        let pact = piston_tilt_projector(positions, tip_tilt_mirror);
        let (slave_map, slaved) = slave_map(&(&pis * &interaction), positions, slave_threshold);
        let actuator_map = &pact * &slave_map;
        let im = &pis * &interaction * &actuator_map;
        let mm = slave_map.ncols();
        let svd = im
            .thin_svd()
            .map_err(|e| HardwareError(format!("SVD of the interaction matrix failed: {e:?}")))?;
        let s = svd.S().column_vector();
        let k_all = s.nrows();
        let singular_values: Vec<f64> = (0..k_all).map(|i| s[i]).collect();
        let smax = singular_values.first().copied().unwrap_or(0.0);
        if smax.is_nan() || smax <= 0.0 {
            return Err(HardwareError("the DM does not move the spots: the interaction matrix is zero; check the DM and the light source".into()));
        }
        let k = singular_values
            .iter()
            .take_while(|&&v| v >= cutoff * smax)
            .count();
        let u = svd.U();
        let v = svd.V();
        let vk = Mat::<f64>::from_fn(mm, k, |i, j| v[(i, j)]);
        let uk_scaled = Mat::<f64>::from_fn(rows, k, |i, j| u[(i, j)] / singular_values[j]);
        let controlled_modes = &actuator_map * &vk;
        let r = -(&controlled_modes * uk_scaled.transpose() * &pis);
        let reconstructor = (0..m)
            .flat_map(|i| (0..rows).map(move |j| (i, j)))
            .map(|(i, j)| r[(i, j)] as f32)
            .collect();
        tracing::info!(
            subapertures = n,
            actuators = m,
            controlled_modes = k,
            slaved = slaved.len(),
            condition = smax / singular_values[k - 1],
            "control matrix built"
        );
        Ok(Calibration {
            camera,
            centroider,
            reference_slopes_px,
            interaction,
            reconstructor,
            tt_reconstructor,
            singular_values,
            controlled_modes,
            slaved,
            stroke_nm,
            tt_stroke_nm_per_m,
            interaction_noise_px_per_nm: f64::NAN,
        })
    }
}

/// S (M × masters): the identity on controlled actuators; a slaved actuator
/// (interaction column norm below `threshold` × the median) takes the mean
/// of its controlled neighbours within 1.5 pitch, or else within 2.9 pitch.
fn slave_map(
    interaction: &Mat<f64>,
    positions: &[(f64, f64)],
    threshold: f64,
) -> (Mat<f64>, Vec<usize>) {
    let m = positions.len();
    let norms = column_norms(interaction);
    let median = median_of(norms.clone());
    let slaved: Vec<usize> = (0..m).filter(|&a| norms[a] < threshold * median).collect();
    let masters: Vec<usize> = (0..m).filter(|a| !slaved.contains(a)).collect();
    let pitch = actuator_pitch(positions);
    let mut s = Mat::<f64>::zeros(m, masters.len());
    for (col, &a) in masters.iter().enumerate() {
        s[(a, col)] = 1.0;
    }
    for &a in &slaved {
        for radius in [1.5, 2.9] {
            let near: Vec<usize> = (0..masters.len())
                .filter(|&c| {
                    let (p, q) = (positions[a], positions[masters[c]]);
                    ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt() <= radius * pitch
                })
                .collect();
            if !near.is_empty() {
                for &c in &near {
                    s[(a, c)] = 1.0 / near.len() as f64;
                }
                break;
            }
        }
    }
    (s, slaved)
}

/// Entry (a, p) of the Sylvester Hadamard matrix of order 2^k: (−1)^popcount(a ∧ p).
fn hadamard_sign(a: usize, p: usize) -> f64 {
    if (a & p).count_ones().is_multiple_of(2) {
        1.0
    } else {
        -1.0
    }
}

/// In place, v ← H·v for the Sylvester Hadamard matrix H of order v.len()
/// (a power of two): the fast Walsh–Hadamard transform, P·log₂P additions.
fn walsh_hadamard(v: &mut [f64]) {
    assert!(v.len().is_power_of_two());
    let mut h = 1;
    while h < v.len() {
        for block in v.chunks_exact_mut(2 * h) {
            let (lo, hi) = block.split_at_mut(h);
            for (x, y) in lo.iter_mut().zip(hi.iter_mut()) {
                (*x, *y) = (*x + *y, *x - *y);
            }
        }
        h *= 2;
    }
}

/// A log line at every tenth of the pokes, where there are enough of them
/// for calibration to take a while (a large DM: minutes).
struct Progress {
    total: usize,
}

impl Progress {
    fn new(total: usize) -> Progress {
        Progress { total }
    }

    fn at(&self, done: usize) {
        if self.total >= 1000 && done > 0 && done.is_multiple_of(self.total.div_ceil(10)) {
            tracing::info!(
                done,
                of = self.total,
                "calibration: push-pull pokes of the DM"
            );
        }
    }
}

/// The Euclidean norm of each column: an actuator's response over all slopes.
fn column_norms(interaction: &Mat<f64>) -> Vec<f64> {
    (0..interaction.ncols())
        .map(|a| {
            (0..interaction.nrows())
                .map(|i| interaction[(i, a)].powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect()
}

/// The upper median (the middle value, or the upper of the two middle ones).
fn median_of(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The actuator pitch: the distance from the first actuator to its nearest neighbour, m.
fn actuator_pitch(positions: &[(f64, f64)]) -> f64 {
    positions
        .iter()
        .skip(1)
        .map(|p| ((p.0 - positions[0].0).powi(2) + (p.1 - positions[0].1).powi(2)).sqrt())
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast transform is the product by the matrix of hadamard_sign, and
    /// that matrix is orthogonal with H·H = P·I (checked entry by entry).
    #[test]
    fn walsh_hadamard_is_the_sylvester_matrix() {
        let p = 16;
        for a in 0..p {
            for b in 0..p {
                let hh: f64 = (0..p)
                    .map(|k| hadamard_sign(a, k) * hadamard_sign(k, b))
                    .sum();
                assert_eq!(hh, if a == b { p as f64 } else { 0.0 });
            }
        }
        let v: Vec<f64> = (0..p)
            .map(|k| (k as f64 * 0.7).sin() + 0.1 * k as f64)
            .collect();
        let mut fast = v.clone();
        walsh_hadamard(&mut fast);
        for (a, f) in fast.iter().enumerate() {
            let direct: f64 = (0..p).map(|k| hadamard_sign(a, k) * v[k]).sum();
            assert!((f - direct).abs() < 1e-12, "{a}: {f} vs {direct}");
        }
    }
}
