//! A median and a standard deviation: the one statistic of a set of frames
//! that status, the summaries and the experiment reports give.

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Stat {
    pub median: f64,
    pub std: f64,
}

impl Stat {
    /// The median and the (population) standard deviation of `values`,
    /// sorted in place; NaN for none.
    pub fn of(values: &mut [f64]) -> Stat {
        if values.is_empty() {
            return Stat {
                median: f64::NAN,
                std: f64::NAN,
            };
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        values.sort_by(|a, b| a.total_cmp(b));
        let mid = values.len() / 2;
        let median = if values.len() % 2 == 1 {
            values[mid]
        } else {
            0.5 * (values[mid - 1] + values[mid])
        };
        Stat { median, std }
    }
}
