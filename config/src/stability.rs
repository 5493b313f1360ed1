//! Stability of the leaky integrator behind a (possibly fractional) delay.
//!
//! Loop: e_k = φ_k − m_k, m_k = (1−f)·c_{k−d} + f·c_{k−d−1} (d = ⌊L⌋, f = L − d),
//! c_k = leak·c_{k−1} + g·e_k. Its characteristic polynomial is
//! z^{d+1} − leak·z^d + g·((1−f)·z + f); the loop is stable when every root
//! lies inside the unit circle, which the Schur–Cohn recursion decides
//! without computing the roots.

/// Characteristic polynomial coefficients, lowest power first.
fn characteristic(latency_frames: f64, leak: f64, gain: f64) -> Vec<f64> {
    let d = latency_frames.floor() as usize;
    let f = latency_frames - d as f64;
    let mut a = vec![0.0; d + 2];
    a[d + 1] = 1.0;
    a[d] -= leak;
    a[1] += gain * (1.0 - f);
    a[0] += gain * f;
    a
}

/// Schur–Cohn: all roots of the real polynomial strictly inside |z| < 1.
fn roots_inside_unit_circle(coefficients: &[f64]) -> bool {
    let mut a: Vec<f64> = coefficients.to_vec();
    while a.len() > 1 && a[a.len() - 1] == 0.0 {
        a.pop();
    }
    while a.len() > 1 {
        let n = a.len() - 1;
        let (a0, an) = (a[0], a[n]);
        if a0.abs() >= an.abs() {
            return false;
        }
        // p_{k-1}(z) = (a_n p(z) − a_0 p*(z)) / z
        let b: Vec<f64> = (0..n).map(|i| an * a[i + 1] - a0 * a[n - 1 - i]).collect();
        a = b;
        // Normalise to avoid underflow over many stages.
        let scale = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if scale == 0.0 {
            return false;
        }
        a.iter_mut().for_each(|x| *x /= scale);
    }
    true
}

/// Whether the leaky integrator with this gain is stable behind this delay.
pub fn integrator_is_stable(latency_frames: f64, leak: f64, gain: f64) -> bool {
    roots_inside_unit_circle(&characteristic(latency_frames, leak, gain))
}

/// The largest stable gain (to 1e-6) of the leaky integrator behind this delay.
pub fn integrator_gain_limit(latency_frames: f64, leak: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 4.0);
    if integrator_is_stable(latency_frames, leak, hi) {
        return hi;
    }
    while hi - lo > 1e-6 {
        let mid = 0.5 * (lo + hi);
        if integrator_is_stable(latency_frames, leak, mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}
