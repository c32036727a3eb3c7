//! Running per-dimension statistics (`min`, `max`, `mean`, `std`,
//! `count`) as LeRobot's `meta/stats.json` holds them.

use serde_json::{Value, json};

/// Statistics of one feature, accumulated value by value.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Running {
    count: u64,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Running {
    /// Empty statistics of a `dim`-wide feature.
    pub fn new(dim: usize) -> Self {
        Running {
            count: 0,
            sum: vec![0.0; dim],
            sumsq: vec![0.0; dim],
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
        }
    }

    /// Adds one sample (`dim` values); extra or missing values are ignored.
    pub fn push(&mut self, values: impl IntoIterator<Item = f64>) {
        for (i, v) in values.into_iter().take(self.sum.len()).enumerate() {
            self.sum[i] += v;
            self.sumsq[i] += v * v;
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
        }
        self.count += 1;
    }

    /// Adds `n` samples summarised by their per-dimension sums, sums of
    /// squares, minima and maxima (the image statistics, per channel).
    pub fn push_summary(&mut self, n: u64, other: &Running) {
        for i in 0..self.sum.len().min(other.sum.len()) {
            self.sum[i] += other.sum[i];
            self.sumsq[i] += other.sumsq[i];
            self.min[i] = self.min[i].min(other.min[i]);
            self.max[i] = self.max[i].max(other.max[i]);
        }
        self.count += n;
    }

    /// Merges another feature's statistics into these.
    pub fn merge(&mut self, other: &Running) {
        self.push_summary(other.count, other);
    }

    /// Samples seen.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Per-dimension mean and standard deviation (population), over
    /// `denominator` samples per dimension.
    fn moments(&self, denominator: f64) -> (Vec<f64>, Vec<f64>) {
        let n = denominator.max(1.0);
        self.sum
            .iter()
            .zip(&self.sumsq)
            .map(|(s, q)| {
                let mean = s / n;
                (mean, (q / n - mean * mean).max(0.0).sqrt())
            })
            .unzip()
    }

    /// `{"min", "max", "mean", "std", "count"}`, each value list wrapped
    /// by `wrap` (identity for vectors, `[[v]]` per channel for images);
    /// `denominator` is the number of values per dimension.
    pub fn to_json(&self, denominator: f64, wrap: fn(f64) -> Value) -> Value {
        let (mean, std) = self.moments(denominator);
        let finite = |v: &f64| if v.is_finite() { *v } else { 0.0 };
        let list = |v: &[f64]| Value::Array(v.iter().map(|x| wrap(finite(x))).collect());
        json!({
            "min": list(&self.min),
            "max": list(&self.max),
            "mean": list(&mean),
            "std": list(&std),
            "count": [self.count],
        })
    }
}

/// A plain number.
pub(crate) fn scalar(v: f64) -> Value {
    json!(v)
}

/// `[[v]]`: one image channel's statistic, shape `(1, 1)`.
pub(crate) fn channel(v: f64) -> Value {
    json!([[v]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_min_max_count() {
        let mut r = Running::new(2);
        r.push([1.0, 10.0]);
        r.push([3.0, 10.0]);
        let j = r.to_json(r.count() as f64, scalar);
        assert_eq!(j["min"], json!([1.0, 10.0]));
        assert_eq!(j["max"], json!([3.0, 10.0]));
        assert_eq!(j["mean"], json!([2.0, 10.0]));
        assert_eq!(j["std"], json!([1.0, 0.0]));
        assert_eq!(j["count"], json!([2]));
        let mut m = Running::new(2);
        m.merge(&r);
        m.merge(&r);
        assert_eq!(
            m.to_json(m.count() as f64, scalar)["mean"],
            json!([2.0, 10.0])
        );
        assert_eq!(m.count(), 4);
        assert_eq!(
            Running::new(1).to_json(0.0, channel)["min"],
            json!([[[0.0]]])
        );
    }
}
