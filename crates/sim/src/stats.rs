//! Uncertainty of a success rate measured on a few dozen episodes.

/// z for a two-sided 95 % interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// Wilson score interval of a binomial proportion: `successes` of `n` episodes, `z` standard
/// errors wide ([`Z_95`] for 95 %). Unlike the normal approximation it stays inside [0, 1] and
/// keeps a width at 0 or `n` successes — where a random policy (0 of 30) and a strong one sit.
/// `n = 0` says nothing: (0, 1).
pub fn wilson_interval(successes: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (successes.min(n) as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// One-sided Fisher exact test that policy A's success rate is above policy B's: the
/// probability, with the `k_a + k_b` successes spread over the `n_a + n_b` episodes at random,
/// that A gets `k_a` of them or more. Exact at any count, including B's 0 of 30.
pub fn fisher_greater(k_a: usize, n_a: usize, k_b: usize, n_b: usize) -> f64 {
    let (k_a, k_b) = (k_a.min(n_a), k_b.min(n_b));
    let (n, k) = (n_a + n_b, k_a + k_b);
    // ln(i!) for i ≤ n: evaluations run hundreds of episodes, so the table is small
    let mut ln_fact = vec![0.0f64; n + 1];
    for i in 1..=n {
        ln_fact[i] = ln_fact[i - 1] + (i as f64).ln();
    }
    let ln_choose = |m: usize, r: usize| ln_fact[m] - ln_fact[r] - ln_fact[m - r];
    let total = ln_choose(n, n_a);
    let tail: f64 = (k_a..=k.min(n_a))
        .filter(|&x| k - x <= n_b)
        .map(|x| (ln_choose(k, x) + ln_choose(n - k, n_a - x) - total).exp())
        .sum();
    tail.min(1.0)
}

/// One-sided exact McNemar test on paired episodes: of the episodes exactly one of two policies
/// solved, A alone solved `only_a` and B alone `only_b`; with no difference each of those
/// `n = only_a + only_b` is A's with probability 1/2, so p = P(X >= only_a), X ~ Bin(n, 1/2).
/// Episodes both or neither solved carry no evidence. No discordant episode: 1.
pub fn mcnemar_greater(only_a: usize, only_b: usize) -> f64 {
    let n = only_a + only_b;
    let mut ln_fact = vec![0.0f64; n + 1];
    for i in 1..=n {
        ln_fact[i] = ln_fact[i - 1] + (i as f64).ln();
    }
    let half_n = n as f64 * std::f64::consts::LN_2;
    let tail: f64 = (only_a..=n)
        .map(|x| (ln_fact[n] - ln_fact[x] - ln_fact[n - x] - half_n).exp())
        .sum();
    tail.min(1.0)
}

/// A p-value as the tables print it: three decimals, or `< 0.001`.
pub fn p_cell(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".into()
    } else {
        format!("{p:.3}")
    }
}

/// `k/n (lo–hi)`: episodes solved of those run and the rate's 95 % Wilson interval in %.
pub fn interval_cell(successes: usize, n: usize) -> String {
    let (lo, hi) = wilson_interval(successes, n, Z_95);
    format!("{successes}/{n} ({:.1}–{:.1})", 100.0 * lo, 100.0 * hi)
}

/// One line setting a policy's per-suite successes against a baseline's on the same episodes
/// (one-sided Fisher exact p per suite, and on which suites it is above at p < 0.05): what the
/// demo prints against random and `sim eval`'s report carries. `suites` and `baseline` are
/// `(suite, solved, episodes)` in the same order.
pub fn versus_baseline(
    label: &str,
    suites: &[(String, usize, usize)],
    baseline_name: &str,
    baseline: &[(String, usize, usize)],
) -> String {
    let mut ps = Vec::new();
    let (mut above, mut not) = (Vec::new(), Vec::new());
    for ((name, k, n), (_, kb, nb)) in suites.iter().zip(baseline) {
        let p = fisher_greater(*k, *n, *kb, *nb);
        ps.push(format!("{name} {}", p_cell(p)));
        if p < 0.05 {
            above.push(name.as_str());
        } else {
            not.push(name.as_str());
        }
    }
    let verdict = match (above.is_empty(), not.is_empty()) {
        (false, true) => "every suite".to_string(),
        (true, _) => format!("none ({})", not.join(", ")),
        (false, false) => format!("{}, not on {}", above.join(", "), not.join(", ")),
    };
    format!(
        "{label} against {baseline_name}, one-sided Fisher exact p: {}; above it at p < 0.05 on {verdict}",
        ps.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-4 && (a.1 - b.1).abs() < 1e-4
    }

    #[test]
    fn matches_the_textbook_values() {
        // computed from the closed form in Python (p = k/n, z = 1.96)
        assert!(close(wilson_interval(3, 30, Z_95), (0.034600, 0.256211)));
        assert!(close(wilson_interval(19, 30, Z_95), (0.455136, 0.781261)));
        assert!(close(wilson_interval(0, 30, Z_95), (0.0, 0.113513)));
        assert!(close(wilson_interval(30, 30, Z_95), (0.886487, 1.0)));
    }

    #[test]
    fn fisher_matches_exact_hypergeometric_tails() {
        // Python: sum(comb(K,x)*comb(N-K,n1-x) for x in range(a, min(K,n1)+1)) / comb(N,n1)
        let cases = [
            ((3, 30, 0, 30), 0.118_644_067_796_610_17),
            ((6, 60, 0, 60), 0.013_705_816_774_870_483),
            ((19, 30, 0, 30), 2.671_520_015_709_195_4e-8),
            ((5, 30, 2, 30), 0.211_904_954_991_484_87),
            ((12, 120, 0, 120), 0.000_182_871_493_981_101_6),
        ];
        for ((ka, na, kb, nb), want) in cases {
            let got = fisher_greater(ka, na, kb, nb);
            assert!(
                (got / want - 1.0).abs() < 1e-9,
                "{ka}/{na} vs {kb}/{nb}: {got} vs {want}"
            );
        }
        // no evidence either way, and a worse A
        assert_eq!(fisher_greater(0, 30, 0, 30), 1.0);
        assert!(fisher_greater(0, 30, 5, 30) > 0.99);
    }

    #[test]
    fn mcnemar_matches_binomial_tails() {
        // Python: sum(comb(n, x) for x in range(a, n + 1)) / 2**n, n = a + b
        let cases = [
            ((7, 1), 0.03515625),
            ((10, 3), 0.046142578125),
            ((3, 3), 0.65625),
            ((20, 8), 0.017_849_069_088_697_433),
            ((0, 4), 1.0),
        ];
        for ((a, b), want) in cases {
            let got = mcnemar_greater(a, b);
            assert!((got - want).abs() < 1e-7, "{a}/{b}: {got} vs {want}");
        }
        assert_eq!(mcnemar_greater(0, 0), 1.0);
        // the direction matters: B above A is no evidence for A
        assert!(mcnemar_greater(1, 7) > 0.99);
    }

    #[test]
    fn more_episodes_narrow_it_and_nothing_known_is_everything() {
        let (lo30, hi30) = wilson_interval(3, 30, Z_95);
        let (lo120, hi120) = wilson_interval(12, 120, Z_95);
        assert!(lo120 > lo30 && hi120 < hi30);
        assert_eq!(wilson_interval(0, 0, Z_95), (0.0, 1.0));
        // more successes than episodes is clamped, not a NaN
        assert_eq!(wilson_interval(5, 3, Z_95), wilson_interval(3, 3, Z_95));
    }
}
