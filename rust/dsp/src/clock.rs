//! Capture clock: maps capture sample indices to monotonic time by a least-squares line
//! `t = t0 + n / rate`, so that the true (drifting) device rate and the start time are known.

/// An online least-squares fit of capture time against sample index (Welford updates, so long
/// streams keep full precision).
#[derive(Debug, Clone)]
pub struct CaptureClock {
    nominal_rate: f64,
    count: u64,
    mean_n: f64,
    mean_t: f64,
    s_nn: f64,
    s_nt: f64,
    last_t: Option<f64>,
}

impl CaptureClock {
    pub fn new(nominal_rate: f64) -> Self {
        CaptureClock {
            nominal_rate,
            count: 0,
            mean_n: 0.0,
            mean_t: 0.0,
            s_nn: 0.0,
            s_nt: 0.0,
            last_t: None,
        }
    }

    /// The time of the last observation (capture times must not go backwards).
    pub fn last_time(&self) -> Option<f64> {
        self.last_t
    }

    pub fn observations(&self) -> u64 {
        self.count
    }

    /// Adds one observation: sample `n` was captured at time `t`.
    pub fn add(&mut self, n: f64, t: f64) {
        self.count += 1;
        let k = self.count as f64;
        let dn = n - self.mean_n;
        self.mean_n += dn / k;
        let dt = t - self.mean_t;
        self.mean_t += dt / k;
        self.s_nn += dn * (n - self.mean_n);
        self.s_nt += dn * (t - self.mean_t);
        self.last_t = Some(t);
    }

    /// Seconds per sample: the fitted slope once two distinct indices were seen, else nominal.
    fn slope(&self) -> f64 {
        if self.count >= 2 && self.s_nn > 0.0 {
            let s = self.s_nt / self.s_nn;
            if s.is_finite() && s > 0.0 {
                return s;
            }
        }
        1.0 / self.nominal_rate
    }

    /// The fitted sample rate in Hz (nominal until the fit is defined).
    pub fn rate(&self) -> f64 {
        1.0 / self.slope()
    }

    /// Capture time of sample `n`, or None before any observation.
    pub fn time_of_sample(&self, n: f64) -> Option<f64> {
        (self.count > 0).then(|| self.mean_t + (n - self.mean_n) * self.slope())
    }

    /// Sample index (fractional) captured at time `t`, or None before any observation.
    pub fn sample_at_time(&self, t: f64) -> Option<f64> {
        (self.count > 0).then(|| self.mean_n + (t - self.mean_t) / self.slope())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_rate_and_start_through_jitter() {
        let mut c = CaptureClock::new(32000.0);
        assert!(c.time_of_sample(0.0).is_none());
        let true_rate = 32000.0 * (1.0 + 120e-6);
        let t0 = 1234.5;
        let mut seed = 7u64;
        for b in 0..600u64 {
            let n = (b * 1067) as f64;
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let jitter = ((seed >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 1e-4;
            c.add(n, t0 + n / true_rate + jitter);
        }
        assert!((c.rate() - true_rate).abs() < 0.5, "rate {}", c.rate());
        assert!((c.time_of_sample(0.0).unwrap() - t0).abs() < 2e-5);
        let n = c.sample_at_time(t0 + 10.0).unwrap();
        assert!((n - 10.0 * true_rate).abs() < 1.0);
    }

    #[test]
    fn one_point_uses_nominal_rate() {
        let mut c = CaptureClock::new(16000.0);
        c.add(1600.0, 5.0);
        assert_eq!(c.rate(), 16000.0);
        assert!((c.time_of_sample(0.0).unwrap() - 4.9).abs() < 1e-12);
    }
}
