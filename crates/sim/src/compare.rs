//! Policies played on the same episodes, compared over several training seeds: success pooled
//! over the seeds with Wilson intervals, and exact paired tests on the episodes both policies
//! played (`dualcot sim compare`, and the table `dualcot demo --ablation --seeds` prints).
//!
//! A run directory holds `seed-<s>/report-<variant>/report.json`, one evaluation per trained
//! variant and seed; within a seed every variant plays the same initial states, so an episode
//! (suite, task, initial state) is a pair across variants and the paired test pools those pairs
//! over seeds.

use crate::eval::EvalReport;
use crate::stats::{interval_cell, mcnemar_greater, p_cell};
use crate::task::Suite;
use crate::SimError;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The evaluations of a multi-seed ablation: `reports[variant][seed]`.
pub struct Ablation {
    reports: BTreeMap<String, BTreeMap<u64, EvalReport>>,
}

/// How two policies did on the episodes both played: solved by both, by A alone, by B alone,
/// by neither. Only the discordant episodes (A alone, B alone) tell them apart.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Paired {
    pub both: usize,
    pub only_a: usize,
    pub only_b: usize,
    pub neither: usize,
}

impl Paired {
    pub fn episodes(&self) -> usize {
        self.both + self.only_a + self.only_b + self.neither
    }

    /// One-sided exact McNemar p that A solves more of these episodes than B.
    pub fn p_a_above(&self) -> f64 {
        mcnemar_greater(self.only_a, self.only_b)
    }

    fn add(&mut self, o: Paired) {
        self.both += o.both;
        self.only_a += o.only_a;
        self.only_b += o.only_b;
        self.neither += o.neither;
    }
}

/// Pairs the episodes of `a` and `b` (of `suite`, or all) by (suite, task, initial state);
/// the two reports must have played exactly the same ones.
pub fn pair(a: &EvalReport, b: &EvalReport, suite: Option<Suite>) -> Result<Paired, SimError> {
    let outcomes = |r: &EvalReport| -> BTreeMap<(String, usize, usize), bool> {
        r.episodes
            .iter()
            .filter(|e| suite.is_none_or(|s| e.suite == s))
            .map(|e| {
                (
                    (e.suite.name().to_string(), e.task_index, e.init_index),
                    e.success,
                )
            })
            .collect()
    };
    let (oa, ob) = (outcomes(a), outcomes(b));
    if let Some(k) = oa
        .keys()
        .find(|k| !ob.contains_key(*k))
        .or_else(|| ob.keys().find(|k| !oa.contains_key(*k)))
    {
        return Err(SimError::Config(format!(
            "`{}` (seed {}) and `{}` (seed {}) did not play the same episodes: {} task {} from \
             initial state {} is in one report only",
            a.policy, a.seed, b.policy, b.seed, k.0, k.1, k.2
        )));
    }
    let mut p = Paired::default();
    for (k, &sa) in &oa {
        match (sa, ob[k]) {
            (true, true) => p.both += 1,
            (true, false) => p.only_a += 1,
            (false, true) => p.only_b += 1,
            (false, false) => p.neither += 1,
        }
    }
    Ok(p)
}

/// Table 4's order: no CoT, the visual stream, the linguistic stream, both; a variant is
/// `<cot>` or `<cot>-<teacher>`.
fn order_key(variant: &str) -> (usize, String) {
    let cot = variant.split('-').next().unwrap_or(variant);
    let rank = ["none", "visual", "linguistic", "both"]
        .iter()
        .position(|c| *c == cot)
        .unwrap_or(4);
    (rank, variant.to_string())
}

fn pct(k: usize, n: usize) -> f64 {
    100.0 * k as f64 / n.max(1) as f64
}

impl Ablation {
    /// `(variant, seed, report)` triples; a variant and seed may appear once.
    pub fn new(runs: Vec<(String, u64, EvalReport)>) -> Result<Self, SimError> {
        let mut reports: BTreeMap<String, BTreeMap<u64, EvalReport>> = BTreeMap::new();
        for (variant, seed, report) in runs {
            if reports
                .entry(variant.clone())
                .or_default()
                .insert(seed, report)
                .is_some()
            {
                return Err(SimError::Config(format!(
                    "two evaluations of variant `{variant}` for seed {seed}"
                )));
            }
        }
        let suites = |r: &EvalReport| r.suites.iter().map(|s| s.suite).collect::<Vec<_>>();
        let mut all = reports
            .iter()
            .flat_map(|(v, by_seed)| by_seed.iter().map(move |(seed, r)| (v, seed, r)));
        let Some((v0, seed0, first)) = all.next() else {
            return Err(SimError::Config("no evaluations to compare".into()));
        };
        // pooled rates are per suite: every evaluation must have run the same suites
        if let Some((v, seed, r)) = all.find(|(_, _, r)| suites(r) != suites(first)) {
            let names = |r: &EvalReport| {
                suites(r)
                    .iter()
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            return Err(SimError::Config(format!(
                "`{v}` (seed {seed}) evaluated the suites {}, `{v0}` (seed {seed0}) {}",
                names(r),
                names(first)
            )));
        }
        Ok(Self { reports })
    }

    /// Reads `dir/seed-<s>/report-<variant>/report.json` for every seed and variant there.
    pub fn load(dir: &Path) -> Result<Self, SimError> {
        let io = |path: &Path, source| SimError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut runs = Vec::new();
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| io(dir, e))?
            .collect::<Result<_, _>>()
            .map_err(|e| io(dir, e))?;
        entries.sort_by_key(|e| e.file_name());
        for seed_dir in entries {
            let name = seed_dir.file_name().to_string_lossy().into_owned();
            let Some(seed) = name.strip_prefix("seed-") else {
                continue;
            };
            let seed: u64 = seed.parse().map_err(|_| {
                SimError::Config(format!(
                    "{}: a seed directory is named seed-<integer>",
                    seed_dir.path().display()
                ))
            })?;
            let path = seed_dir.path();
            let mut variants: Vec<_> = std::fs::read_dir(&path)
                .map_err(|e| io(&path, e))?
                .collect::<Result<_, _>>()
                .map_err(|e| io(&path, e))?;
            variants.sort_by_key(|e| e.file_name());
            for v in variants {
                let vname = v.file_name().to_string_lossy().into_owned();
                let Some(variant) = vname.strip_prefix("report-") else {
                    continue;
                };
                let file = v.path().join("report.json");
                if !file.is_file() {
                    continue; // an evaluation still running, or one that failed
                }
                let text = std::fs::read_to_string(&file).map_err(|e| io(&file, e))?;
                let report: EvalReport = serde_json::from_str(&text).map_err(|e| {
                    SimError::Config(format!("{}: not an evaluation report: {e}", file.display()))
                })?;
                runs.push((variant.to_string(), seed, report));
            }
        }
        if runs.is_empty() {
            return Err(SimError::Config(format!(
                "{}: no seed-<s>/report-<variant>/report.json found",
                dir.display()
            )));
        }
        Self::new(runs)
    }

    /// The variants in Table 4's order.
    pub fn variants(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.reports.keys().map(String::as_str).collect();
        v.sort_by_key(|v| order_key(v));
        v
    }

    /// The suites of the first report, in its order (every report must have them).
    fn suites(&self) -> Vec<Suite> {
        self.reports
            .values()
            .flat_map(|m| m.values())
            .next()
            .map(|r| r.suites.iter().map(|s| s.suite).collect())
            .unwrap_or_default()
    }

    /// Solved and played, per suite in [`Self::suites`]'s order, pooled over `seeds`.
    fn pooled(&self, variant: &str, seeds: &BTreeSet<u64>) -> Vec<(usize, usize)> {
        let suites = self.suites();
        let mut counts = vec![(0, 0); suites.len()];
        for (seed, r) in &self.reports[variant] {
            if !seeds.contains(seed) {
                continue;
            }
            for (c, suite) in counts.iter_mut().zip(&suites) {
                if let Some(s) = r.suites.iter().find(|s| s.suite == *suite) {
                    c.0 += s.successes;
                    c.1 += s.episodes;
                }
            }
        }
        counts
    }

    fn seeds_of(&self, variant: &str) -> BTreeSet<u64> {
        self.reports[variant].keys().copied().collect()
    }

    /// The comparisons the paper's claims are about, among the variants present: each
    /// visual-stream variant against no CoT, each two-stream variant against the linguistic
    /// stream alone, and, per stream, each teacher against the first one (by name).
    pub fn default_pairs(&self) -> Vec<(String, String)> {
        let vs = self.variants();
        let has = |v: &str| vs.contains(&v);
        let mut pairs = Vec::new();
        for (stream, base) in [("visual", "none"), ("both", "linguistic")] {
            let with: Vec<&str> = vs
                .iter()
                .copied()
                .filter(|v| v.split('-').next() == Some(stream))
                .collect();
            if has(base) {
                pairs.extend(with.iter().map(|v| (v.to_string(), base.to_string())));
            }
            if let Some((first, rest)) = with.split_first() {
                pairs.extend(rest.iter().map(|v| (v.to_string(), first.to_string())));
            }
        }
        pairs
    }

    /// `a` against `b`, per suite and over all suites, pooled over the seeds both have.
    pub fn paired(&self, a: &str, b: &str) -> Result<(Vec<Paired>, Paired, Vec<u64>), SimError> {
        let unknown = |v: &str| {
            SimError::Config(format!(
                "no variant `{v}` (have: {})",
                self.variants().join(", ")
            ))
        };
        let ra = self.reports.get(a).ok_or_else(|| unknown(a))?;
        let rb = self.reports.get(b).ok_or_else(|| unknown(b))?;
        let suites = self.suites();
        let mut per_suite = vec![Paired::default(); suites.len()];
        let mut all = Paired::default();
        let mut seeds = Vec::new();
        for (seed, x) in ra {
            let Some(y) = rb.get(seed) else { continue };
            seeds.push(*seed);
            for (p, suite) in per_suite.iter_mut().zip(&suites) {
                p.add(pair(x, y, Some(*suite))?);
            }
            all.add(pair(x, y, None)?);
        }
        Ok((per_suite, all, seeds))
    }

    /// The markdown tables: per variant and seed the success per suite and the mean over
    /// suites; pooled over seeds the episodes solved with 95 % Wilson intervals; and `pairs`'
    /// paired exact tests.
    pub fn markdown(&self, pairs: &[(String, String)]) -> Result<String, SimError> {
        let suites = self.suites();
        let names: Vec<&str> = suites.iter().map(|s| s.name()).collect();
        let mut s = format!(
            "Success (%) per seed, and pooled over the seeds (mean of the suites' rates):\n\n| variant | seed | {} | avg |\n|---|---|{}---:|\n",
            names.join(" | "),
            "---:|".repeat(names.len())
        );
        for v in self.variants() {
            for (seed, r) in &self.reports[v] {
                s += &format!("| {v} | {seed} |");
                for suite in &suites {
                    let rate = r.suites.iter().find(|x| x.suite == *suite);
                    s += &rate.map_or(" – |".to_string(), |x| {
                        format!(" {:.1} |", pct(x.successes, x.episodes))
                    });
                }
                s += &format!(" {:.1} |\n", 100.0 * r.overall);
            }
            let counts = self.pooled(v, &self.seeds_of(v));
            let avg = counts.iter().map(|&(k, n)| pct(k, n)).sum::<f64>() / counts.len() as f64;
            s += &format!("| **{v}** | pooled |");
            for &(k, n) in &counts {
                s += &format!(" **{:.1}** |", pct(k, n));
            }
            s += &format!(" **{avg:.1}** |\n");
        }
        s += &format!(
            "\nPooled over seeds: episodes solved, and the rate's 95 % interval (Wilson, %):\n\n| variant | seeds | {} |\n|---|---|{}\n",
            names.join(" | "),
            "---|".repeat(names.len())
        );
        for v in self.variants() {
            let seeds = self.seeds_of(v);
            let list: Vec<String> = seeds.iter().map(u64::to_string).collect();
            s += &format!("| {v} | {} |", list.join(", "));
            for (k, n) in self.pooled(v, &seeds) {
                s += &format!(" {} |", interval_cell(k, n));
            }
            s += "\n";
        }
        if !pairs.is_empty() {
            s += &format!(
                "\nPaired on the episodes both played (same seed, task and initial state), pooled over the seeds both have: episodes only A solved / only B solved, and the one-sided exact McNemar p that A is above B:\n\n| A | B | seeds | {} | all suites | A − B (points) |\n|---|---|---|{}---|---:|\n",
                names.join(" | "),
                "---|".repeat(names.len())
            );
            for (a, b) in pairs {
                let (per_suite, all, seeds) = self.paired(a, b)?;
                let list: Vec<String> = seeds.iter().map(u64::to_string).collect();
                s += &format!("| {a} | {b} | {} |", list.join(", "));
                for p in per_suite.iter().chain(std::iter::once(&all)) {
                    s += &format!(" {}/{} p = {} |", p.only_a, p.only_b, p_cell(p.p_a_above()));
                }
                let diff = pct(all.only_a, all.episodes()) - pct(all.only_b, all.episodes());
                s += &format!(" {diff:+.1} |\n");
            }
        }
        Ok(s)
    }
}

impl Ablation {
    /// The pooled numbers as JSON: per variant its seeds and per suite the episodes solved and
    /// played, the rate and its 95 % Wilson interval, and the mean over suites; per pair the
    /// paired counts and the one-sided p, per suite and over all suites.
    pub fn json(&self, pairs: &[(String, String)]) -> Result<serde_json::Value, SimError> {
        let suites = self.suites();
        let mut variants = serde_json::Map::new();
        for v in self.variants() {
            let seeds = self.seeds_of(v);
            let counts = self.pooled(v, &seeds);
            let mut per_suite = serde_json::Map::new();
            for (suite, &(k, n)) in suites.iter().zip(&counts) {
                let (lo, hi) = crate::stats::wilson_interval(k, n, crate::stats::Z_95);
                per_suite.insert(
                    suite.name().into(),
                    serde_json::json!({"solved": k, "episodes": n, "rate": k as f64 / n.max(1) as f64, "interval": [lo, hi]}),
                );
            }
            let overall = counts
                .iter()
                .map(|&(k, n)| k as f64 / n.max(1) as f64)
                .sum::<f64>()
                / counts.len().max(1) as f64;
            variants.insert(
                v.into(),
                serde_json::json!({"seeds": seeds, "suites": per_suite, "overall": overall}),
            );
        }
        let counts = |p: &Paired| serde_json::json!({"only_a": p.only_a, "only_b": p.only_b, "both": p.both, "neither": p.neither, "p": p.p_a_above()});
        let mut tests = Vec::new();
        for (a, b) in pairs {
            let (per_suite, all, seeds) = self.paired(a, b)?;
            let suites_json: serde_json::Map<String, serde_json::Value> = suites
                .iter()
                .zip(&per_suite)
                .map(|(s, p)| (s.name().to_string(), counts(p)))
                .collect();
            tests.push(serde_json::json!({"a": a, "b": b, "seeds": seeds, "all": counts(&all), "suites": suites_json}));
        }
        Ok(serde_json::json!({"variants": variants, "tests": tests}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{EpisodeResult, SuiteResult};

    /// A report of `outcomes[suite][task][episode]` with initial states `first..`.
    fn report(
        policy: &str,
        seed: u64,
        first: usize,
        outcomes: &[(Suite, Vec<Vec<bool>>)],
    ) -> EvalReport {
        let mut episodes = Vec::new();
        let mut suites = Vec::new();
        for (suite, tasks) in outcomes {
            let mut solved = 0;
            let mut n = 0;
            for (t, eps) in tasks.iter().enumerate() {
                for (e, &success) in eps.iter().enumerate() {
                    episodes.push(EpisodeResult {
                        suite: *suite,
                        task_index: t,
                        init_index: first + e,
                        success,
                        steps: 10,
                        grasps: Default::default(),
                        agreement: Default::default(),
                        subtasks_done: success as usize,
                        subtasks: 1,
                    });
                    solved += success as usize;
                    n += 1;
                }
            }
            suites.push(SuiteResult {
                suite: *suite,
                tasks: vec![],
                episodes: n,
                successes: solved,
                success_rate: solved as f32 / n as f32,
                mean_steps: 10.0,
                max_steps: 100,
                subtasks_done: 0.0,
                grasps: Default::default(),
                agreement: Default::default(),
            });
        }
        let overall = suites.iter().map(|s| s.success_rate).sum::<f32>() / suites.len() as f32;
        EvalReport {
            policy: policy.into(),
            seed,
            replan: 2,
            ensemble: None,
            batch: 64,
            suites,
            episodes,
            overall,
            rollouts: vec![],
        }
    }

    fn ones(pattern: &str) -> Vec<bool> {
        pattern.chars().map(|c| c == '1').collect()
    }

    #[test]
    fn pairs_count_discordant_episodes_and_pool_over_seeds() {
        let sp = Suite::Spatial;
        // seed 0: A solves episodes 0-3 and 6, B 0-1 and 7: A alone 2, 3, 6; B alone 7
        let a0 = report("a", 0, 20, &[(sp, vec![ones("11110010"), ones("0000")])]);
        let b0 = report("b", 0, 20, &[(sp, vec![ones("11000001"), ones("0000")])]);
        let p = pair(&a0, &b0, None).unwrap();
        assert_eq!(
            p,
            Paired {
                both: 2,
                only_a: 3,
                only_b: 1,
                neither: 6
            }
        );
        assert!((p.p_a_above() - 0.3125).abs() < 1e-12);
        // seed 1 on other states: A alone 4 more times, B never
        let a1 = report("a", 1, 21, &[(sp, vec![ones("1111"), ones("00000000")])]);
        let b1 = report("b", 1, 21, &[(sp, vec![ones("0000"), ones("00000000")])]);
        let ab = Ablation::new(vec![
            ("visual-x".into(), 0, a0.clone()),
            ("none".into(), 0, b0.clone()),
            ("visual-x".into(), 1, a1),
            ("none".into(), 1, b1),
        ])
        .unwrap();
        let (per_suite, all, seeds) = ab.paired("visual-x", "none").unwrap();
        assert_eq!(seeds, vec![0, 1]);
        assert_eq!((all.only_a, all.only_b, all.episodes()), (7, 1, 24));
        assert_eq!(per_suite, vec![all]);
        // 7 of the 8 discordant episodes A's: p = 9/256
        assert!((all.p_a_above() - 9.0 / 256.0).abs() < 1e-12);
        assert_eq!(ab.default_pairs(), vec![("visual-x".into(), "none".into())]);
        let md = ab.markdown(&ab.default_pairs()).unwrap();
        assert!(
            md.contains("| visual-x | none | 0, 1 | 7/1 p = 0.035 | 7/1 p = 0.035 | +25.0 |"),
            "{md}"
        );
        // pooled: A 9 of 24 episodes (5 + 4), B 3 of 24
        assert!(md.contains("| visual-x | 0, 1 | 9/24 "), "{md}");
        assert!(
            md.contains("| **none** | pooled | **12.5** | **12.5** |"),
            "{md}"
        );
        let json = ab.json(&ab.default_pairs()).unwrap();
        assert_eq!(json["tests"][0]["all"]["only_a"], 7);
        assert_eq!(json["variants"]["none"]["suites"]["spatial"]["solved"], 3);
    }

    #[test]
    fn different_episodes_and_duplicates_are_errors() {
        let sp = Suite::Spatial;
        let a = report("a", 0, 20, &[(sp, vec![ones("1100")])]);
        let b = report("b", 0, 21, &[(sp, vec![ones("1100")])]);
        let e = pair(&a, &b, None).unwrap_err().to_string();
        assert!(
            e.contains("did not play the same episodes") && e.contains("initial state 20"),
            "{e}"
        );
        let dup = Ablation::new(vec![
            ("none".into(), 0, a.clone()),
            ("none".into(), 0, a.clone()),
        ]);
        assert!(dup
            .err()
            .unwrap()
            .to_string()
            .contains("two evaluations of variant `none` for seed 0"));
        let goal = report("c", 1, 21, &[(Suite::Goal, vec![ones("1100")])]);
        let mixed = Ablation::new(vec![
            ("none".into(), 0, a.clone()),
            ("none".into(), 1, goal),
        ]);
        let e = mixed.err().unwrap().to_string();
        assert!(
            e.contains("`none` (seed 1) evaluated the suites goal, `none` (seed 0) spatial"),
            "{e}"
        );
        let ab = Ablation::new(vec![("none".into(), 0, a)]).unwrap();
        assert!(ab
            .paired("none", "both")
            .unwrap_err()
            .to_string()
            .contains("no variant `both`"));
    }

    #[test]
    fn default_pairs_follow_the_papers_claims() {
        let sp = Suite::Spatial;
        let r = report("a", 0, 20, &[(sp, vec![ones("1")])]);
        let names = [
            "both-depth",
            "none",
            "linguistic",
            "visual-pointmap",
            "visual-depth",
            "both-pointmap",
        ];
        let ab = Ablation::new(
            names
                .iter()
                .map(|n| (n.to_string(), 0, r.clone()))
                .collect(),
        )
        .unwrap();
        assert_eq!(
            ab.variants(),
            vec![
                "none",
                "visual-depth",
                "visual-pointmap",
                "linguistic",
                "both-depth",
                "both-pointmap"
            ]
        );
        let pairs: Vec<String> = ab
            .default_pairs()
            .iter()
            .map(|(a, b)| format!("{a}:{b}"))
            .collect();
        assert_eq!(
            pairs,
            vec![
                "visual-depth:none",
                "visual-pointmap:none",
                "visual-pointmap:visual-depth",
                "both-depth:linguistic",
                "both-pointmap:linguistic",
                "both-pointmap:both-depth"
            ]
        );
    }

    #[test]
    fn a_run_directory_loads_and_names_what_is_wrong() {
        let dir = std::env::temp_dir().join(format!("compare-load-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let sp = Suite::Spatial;
        for (seed, v) in [(0, "none"), (0, "visual"), (1, "none")] {
            let d = dir.join(format!("seed-{seed}/report-{v}"));
            std::fs::create_dir_all(&d).unwrap();
            let r = report(v, seed, 20 + seed as usize, &[(sp, vec![ones("10")])]);
            std::fs::write(d.join("report.json"), serde_json::to_string(&r).unwrap()).unwrap();
        }
        // a report still being written has no report.json yet: not part of the table
        std::fs::create_dir_all(dir.join("seed-1/report-visual")).unwrap();
        let ab = Ablation::load(&dir).unwrap();
        assert_eq!(ab.variants(), vec!["none", "visual"]);
        let (_, all, seeds) = ab.paired("visual", "none").unwrap();
        assert_eq!((seeds, all.episodes()), (vec![0], 2));
        std::fs::write(dir.join("seed-1/report-visual/report.json"), "{").unwrap();
        let e = Ablation::load(&dir).err().unwrap().to_string();
        assert!(
            e.contains("seed-1/report-visual/report.json: not an evaluation report"),
            "{e}"
        );
        std::fs::remove_file(dir.join("seed-1/report-visual/report.json")).unwrap();
        std::fs::create_dir_all(dir.join("seed-x")).unwrap();
        let e = Ablation::load(&dir).err().unwrap().to_string();
        assert!(
            e.contains("seed-x: a seed directory is named seed-<integer>"),
            "{e}"
        );
        let e = Ablation::load(&dir.join("seed-0/report-none"))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("no seed-<s>/report-<variant>/report.json"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
