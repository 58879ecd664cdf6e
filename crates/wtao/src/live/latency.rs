//! A latency histogram the real-time loop fills without allocating: fixed log-linear buckets
//! (0.1 µs wide to 100 µs, 1 µs to 1 ms, 10 µs to 10 ms, 1 ms to 1 s), percentiles read as the
//! upper edge of their bucket (at most 10 % above the true value), the maximum exact.

/// Bucket widths and the value (ns) where each band ends.
const BANDS: [(u64, u64); 4] = [
    (100, 100_000),
    (1_000, 1_000_000),
    (10_000, 10_000_000),
    (1_000_000, 1_000_000_000),
];

/// Latency counts; see the [module documentation](self).
#[derive(Clone, Debug)]
pub struct Histogram {
    counts: Vec<u32>,
    total: u64,
    max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

/// Latency percentiles in µs.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Percentiles {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest.
    pub max_us: f64,
}

impl Histogram {
    /// An empty histogram (its buckets allocated here, once).
    pub fn new() -> Histogram {
        let n = Self::bucket(u64::MAX) + 1;
        Histogram {
            counts: vec![0; n],
            total: 0,
            max_ns: 0,
        }
    }

    fn bucket(ns: u64) -> usize {
        let mut base = 0;
        let mut start = 0;
        for (width, end) in BANDS {
            if ns < end {
                return base + ((ns - start) / width) as usize;
            }
            base += ((end - start) / width) as usize;
            start = end;
        }
        base
    }

    fn upper_edge(bucket: usize) -> u64 {
        let mut base = 0;
        let mut start = 0;
        for (width, end) in BANDS {
            let n = ((end - start) / width) as usize;
            if bucket < base + n {
                return start + (bucket - base + 1) as u64 * width;
            }
            base += n;
            start = end;
        }
        u64::MAX
    }

    /// Counts one latency.
    pub fn add(&mut self, ns: u64) {
        let b = Self::bucket(ns);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.total += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    /// Latencies counted.
    pub fn count(&self) -> u64 {
        self.total
    }

    /// The latency below which a fraction `q` of the counts lie (ns, a bucket's upper edge, never
    /// above the maximum); 0 when empty.
    pub fn quantile(&self, q: f64) -> u64 {
        if self.total == 0 {
            return 0;
        }
        let rank = ((q * self.total as f64).ceil() as u64).clamp(1, self.total);
        let mut seen = 0u64;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += u64::from(c);
            if seen >= rank {
                return Self::upper_edge(b).min(self.max_ns);
            }
        }
        self.max_ns
    }

    /// p50, p99, p99.9 and the maximum, in µs.
    pub fn percentiles(&self) -> Percentiles {
        let us = |ns: u64| ns as f64 / 1e3;
        Percentiles {
            p50_us: us(self.quantile(0.5)),
            p99_us: us(self.quantile(0.99)),
            p999_us: us(self.quantile(0.999)),
            max_us: us(self.max_ns),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_within_a_bucket_of_the_sorted_values() {
        let mut h = Histogram::new();
        let values: Vec<u64> = (0..10_000u64)
            .map(|i| (i * 7919) % 2_000_000 + 500)
            .collect();
        for &v in &values {
            h.add(v);
        }
        let mut sorted = values.clone();
        sorted.sort();
        for q in [0.5, 0.99, 0.999] {
            let exact = sorted[(q * sorted.len() as f64).ceil() as usize - 1];
            let got = h.quantile(q);
            assert!(
                got >= exact && got as f64 <= exact as f64 * 1.1 + 100.0,
                "{q}: {got} vs {exact}"
            );
        }
        assert_eq!(h.quantile(1.0), *sorted.last().unwrap());
        assert_eq!(Histogram::new().quantile(0.5), 0);
        // Band edges.
        assert_eq!(Histogram::bucket(99), 0);
        assert_eq!(Histogram::upper_edge(Histogram::bucket(100_000)), 101_000);
    }
}
