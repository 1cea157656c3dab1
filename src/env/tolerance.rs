//! dm_control's `rewards.tolerance`, in float64 with exactly its formulas (environments §2), so rewards match bit for bit.

/// The shape of the fall-off outside the bounds. `S(0) = 1` and `S(1) = value_at_margin`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

impl Sigmoid {
    /// `S(x)` for a distance `x` measured in margins, with `S(1) = v`.
    pub fn eval(self, x: f64, v: f64) -> f64 {
        match self {
            Sigmoid::Gaussian => {
                let s = (-2.0 * v.ln()).sqrt();
                (-0.5 * (x * s) * (x * s)).exp()
            }
            Sigmoid::Hyperbolic => {
                let s = (1.0 / v).acosh();
                1.0 / (x * s).cosh()
            }
            Sigmoid::LongTail => {
                let s = (1.0 / v - 1.0).sqrt();
                1.0 / ((x * s) * (x * s) + 1.0)
            }
            Sigmoid::Reciprocal => {
                let s = 1.0 / v - 1.0;
                1.0 / ((x * s).abs() + 1.0)
            }
            Sigmoid::Cosine => {
                let s = (2.0 * v - 1.0).acos() / std::f64::consts::PI;
                let xs = x * s;
                if xs.abs() < 1.0 {
                    (1.0 + (std::f64::consts::PI * xs).cos()) / 2.0
                } else {
                    0.0
                }
            }
            Sigmoid::Linear => {
                let s = 1.0 - v;
                let xs = x * s;
                if xs.abs() < 1.0 { 1.0 - xs } else { 0.0 }
            }
            Sigmoid::Quadratic => {
                let s = (1.0 - v).sqrt();
                let xs = x * s;
                if xs.abs() < 1.0 { 1.0 - xs * xs } else { 0.0 }
            }
            Sigmoid::TanhSquared => {
                let s = (1.0 - v).sqrt().atanh();
                1.0 - (x * s).tanh().powi(2)
            }
        }
    }
}

/// `tolerance(x, bounds=(lo, hi), margin, sigmoid, value_at_margin)`: 1 inside `[lo, hi]`, falling off with the
/// sigmoid outside, reaching `value_at_margin` at a distance of `margin`.
pub fn tolerance(
    x: f64,
    lo: f64,
    hi: f64,
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    debug_assert!(lo <= hi, "tolerance: lower bound above upper bound");
    debug_assert!(margin >= 0.0, "tolerance: negative margin");
    let in_bounds = lo <= x && x <= hi;
    if margin == 0.0 {
        return if in_bounds { 1.0 } else { 0.0 };
    }
    if in_bounds {
        return 1.0;
    }
    let d = if x < lo {
        (lo - x) / margin
    } else {
        (x - hi) / margin
    };
    sigmoid.eval(d, value_at_margin)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sigmoid_is_one_at_zero_and_value_at_margin_at_one() {
        use Sigmoid::*;
        for s in [
            Gaussian,
            Hyperbolic,
            LongTail,
            Reciprocal,
            Cosine,
            Linear,
            Quadratic,
            TanhSquared,
        ] {
            assert!((s.eval(0.0, 0.1) - 1.0).abs() < 1e-12, "{s:?}");
            assert!(
                (s.eval(1.0, 0.1) - 0.1).abs() < 1e-12,
                "{s:?} at 1: {}",
                s.eval(1.0, 0.1)
            );
        }
    }

    #[test]
    fn closed_forms_of_spec_section_2() {
        // gaussian, v = 0.1, margin M: 0.1^(((lo-x)/M)^2)
        let (lo, m) = (1.2, 0.6);
        for x in [0.0, 0.3, 0.9, 1.1] {
            let t = tolerance(x, lo, f64::INFINITY, m, Sigmoid::Gaussian, 0.1);
            assert!((t - 0.1f64.powf(((lo - x) / m).powi(2))).abs() < 1e-14);
        }
        // linear, v = 0, margin lo: clip(x/lo, 0, 1)
        for x in [-3.0, 0.0, 2.5, 9.9, 10.0, 30.0] {
            let t = tolerance(x, 10.0, f64::INFINITY, 10.0, Sigmoid::Linear, 0.0);
            assert!((t - (x / 10.0).clamp(0.0, 1.0)).abs() < 1e-14, "x={x}");
        }
        // linear, v = 0.5, margin lo/2: clip(x/lo, 0, 1)
        for x in [-1.0, 0.0, 0.7, 4.0, 8.0] {
            let t = tolerance(x, 8.0, f64::INFINITY, 4.0, Sigmoid::Linear, 0.5);
            assert!((t - (x / 8.0).clamp(0.0, 1.0)).abs() < 1e-14, "x={x}");
        }
        // linear, v = 0.5, margin lo: clip(0.5 + 0.5 x/lo, 0, 1)
        for x in [-2.0, -0.5, 0.0, 0.3, 0.5, 3.0] {
            let t = tolerance(x, 0.5, f64::INFINITY, 0.5, Sigmoid::Linear, 0.5);
            assert!(
                (t - (0.5 + 0.5 * x / 0.5).clamp(0.0, 1.0)).abs() < 1e-14,
                "x={x}"
            );
        }
        // margin 0: indicator
        assert_eq!(tolerance(0.5, 0.0, 1.0, 0.0, Sigmoid::Gaussian, 0.1), 1.0);
        assert_eq!(tolerance(1.5, 0.0, 1.0, 0.0, Sigmoid::Gaussian, 0.1), 0.0);
    }
}
