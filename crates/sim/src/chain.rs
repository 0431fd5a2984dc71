//! Where a chain of sub-tasks breaks: for every task with several sub-tasks (`long`), how many
//! episodes got the first one done, how many of those the second, and so on. The success rate
//! alone cannot tell a policy that never finishes the first sub-task from one that finishes it
//! every time and then never moves on to the next.

use crate::eval::{EpisodeResult, EvalReport};
use crate::Suite;

/// Episodes of one task (or suite) by how far along their chain they got.
#[derive(Clone, Debug, PartialEq)]
pub struct ChainCounts {
    pub episodes: usize,
    /// `links[k] = (done, of)`: of the `of` episodes that had sub-task k + 1 to do next (the
    /// first k done, and a task with more than k sub-tasks), `done` got it done too. Over a
    /// suite, a later link counts only the tasks that have it.
    pub links: Vec<(usize, usize)>,
}

impl ChainCounts {
    /// The links of the longest chain among `episodes`.
    fn of(episodes: &[&EpisodeResult]) -> Self {
        let longest = episodes.iter().map(|e| e.subtasks).max().unwrap_or(0);
        let mut c = ChainCounts {
            episodes: episodes.len(),
            links: vec![(0, 0); longest],
        };
        for e in episodes {
            for (k, link) in c.links.iter_mut().enumerate().take(e.subtasks) {
                if e.subtasks_done >= k {
                    link.1 += 1;
                    if e.subtasks_done > k {
                        link.0 += 1;
                    }
                }
            }
        }
        c
    }

    /// Cell k of the table: "done of of (share)"; "–" past the chain's end.
    fn cell(&self, k: usize) -> String {
        match self.links.get(k) {
            None => "–".into(),
            Some(&(n, of)) => format!("{n} of {of} ({:.0}%)", percent(n, of)),
        }
    }
}

/// "1st", "2nd", "3rd", "4th", … for k = 1, 2, 3, 4, … (`long`'s tasks have at most 3).
pub fn ordinal(k: usize) -> String {
    match k {
        1 => "1st".to_string(),
        2 => "2nd".to_string(),
        3 => "3rd".to_string(),
        k => format!("{k}th"),
    }
}

fn percent(n: usize, of: usize) -> f64 {
    if of == 0 {
        0.0
    } else {
        100.0 * n as f64 / of as f64
    }
}

impl EvalReport {
    /// Per task with several sub-tasks, then its suite's total (task `None`); suites whose
    /// tasks all have one sub-task have no rows.
    pub fn subtask_chains(&self) -> Vec<(Suite, Option<usize>, ChainCounts)> {
        let mut rows = Vec::new();
        for suite in self.suites.iter().map(|s| s.suite) {
            let of_suite: Vec<&EpisodeResult> =
                self.episodes.iter().filter(|e| e.suite == suite).collect();
            let total = ChainCounts::of(&of_suite);
            if total.links.len() < 2 {
                continue;
            }
            let mut tasks: Vec<usize> = of_suite.iter().map(|e| e.task_index).collect();
            tasks.sort_unstable();
            tasks.dedup();
            for t in tasks {
                let of_task: Vec<&EpisodeResult> = of_suite
                    .iter()
                    .copied()
                    .filter(|e| e.task_index == t)
                    .collect();
                rows.push((suite, Some(t), ChainCounts::of(&of_task)));
            }
            rows.push((suite, None, total));
        }
        rows
    }

    /// The chains as a markdown table (empty when no task has several sub-tasks).
    pub fn chain_table(&self) -> String {
        let rows = self.subtask_chains();
        let width = rows.iter().map(|r| r.2.links.len()).max().unwrap_or(0);
        if width == 0 {
            return String::new();
        }
        let mut s = String::from("| suite | task | sub-tasks | episodes |");
        for k in 1..=width {
            s += &format!(" {} done |", ordinal(k));
        }
        s += "\n|---|---|---:|---:|";
        s += &"---:|".repeat(width);
        s += "\n";
        for (suite, task, c) in &rows {
            let (suite, task) = match task {
                Some(t) => (suite.name().to_string(), t.to_string()),
                None => (format!("**{}**", suite.name()), "all".to_string()),
            };
            s += &format!("| {suite} | {task} | {} | {} |", c.links.len(), c.episodes);
            for k in 0..width {
                s += &format!(" {} |", c.cell(k));
            }
            s += "\n";
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::EvalReport;

    fn episode(suite: Suite, task_index: usize, done: usize, subtasks: usize) -> EpisodeResult {
        EpisodeResult {
            suite,
            task_index,
            init_index: 0,
            success: done == subtasks,
            steps: 1,
            grasps: Default::default(),
            agreement: Default::default(),
            subtasks_done: done,
            subtasks,
        }
    }

    fn report(episodes: Vec<EpisodeResult>) -> EvalReport {
        let mut suites: Vec<Suite> = episodes.iter().map(|e| e.suite).collect();
        suites.dedup();
        EvalReport {
            policy: "test".into(),
            seed: 0,
            replan: 1,
            ensemble: None,
            batch: 1,
            suites: suites
                .into_iter()
                .map(|suite| crate::eval::SuiteResult {
                    suite,
                    tasks: vec![],
                    episodes: 0,
                    successes: 0,
                    success_rate: 0.0,
                    mean_steps: 0.0,
                    max_steps: 0,
                    subtasks_done: 0.0,
                    grasps: Default::default(),
                    agreement: Default::default(),
                })
                .collect(),
            episodes,
            overall: 0.0,
            rollouts: vec![],
        }
    }

    #[test]
    fn counts_how_far_each_chain_got() {
        let r = report(vec![
            episode(Suite::Goal, 0, 1, 1),
            episode(Suite::Long, 0, 0, 2),
            episode(Suite::Long, 0, 1, 2),
            episode(Suite::Long, 0, 1, 2),
            episode(Suite::Long, 0, 2, 2),
            episode(Suite::Long, 2, 3, 3),
            episode(Suite::Long, 2, 1, 3),
        ]);
        let rows = r.subtask_chains();
        // the one-goal suite has no chain; long has two tasks and its total
        assert_eq!(rows.len(), 3);
        assert_eq!(
            rows[0],
            (
                Suite::Long,
                Some(0),
                ChainCounts {
                    episodes: 4,
                    links: vec![(3, 4), (1, 3)]
                }
            )
        );
        assert_eq!(rows[1].2.links, vec![(2, 2), (1, 2), (1, 1)]);
        // over the suite the 3rd link counts task 2's episodes only: task 0's finished chain
        // (2 of 2 done) had no 3rd sub-task to fail
        assert_eq!(
            rows[2],
            (
                Suite::Long,
                None,
                ChainCounts {
                    episodes: 6,
                    links: vec![(5, 6), (2, 5), (1, 1)]
                }
            )
        );
        let table = r.chain_table();
        assert!(table.contains("| long | 0 | 2 | 4 | 3 of 4 (75%) | 1 of 3 (33%) | – |"));
        assert!(table
            .contains("| **long** | all | 3 | 6 | 5 of 6 (83%) | 2 of 5 (40%) | 1 of 1 (100%) |"));
    }

    #[test]
    fn one_goal_suites_have_no_chain_table() {
        let r = report(vec![
            episode(Suite::Spatial, 0, 1, 1),
            episode(Suite::Object, 3, 0, 1),
        ]);
        assert!(r.subtask_chains().is_empty());
        assert_eq!(r.chain_table(), "");
    }

    #[test]
    fn a_link_no_episode_reached_reads_zero_not_nan() {
        let r = report(vec![episode(Suite::Long, 1, 0, 2)]);
        let table = r.chain_table();
        assert!(table.contains("| long | 1 | 2 | 1 | 0 of 1 (0%) | 0 of 0 (0%) |"));
    }
}
