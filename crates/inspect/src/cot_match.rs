//! Scoring a decoded linguistic CoT against the expert's: position-wise token accuracy over
//! the expert's tokens, exact match of the whole sequence, and exact match of each of the three
//! parts of the paper's CoT format (`State:` / `Location:` / `Action:`), and how far the
//! decoded Location's numbers (metres) are from the expert's when both read the same otherwise.

use serde::Serialize;

pub const PARTS: [&str; 3] = ["State", "Location", "Action"];

/// One frame against one target sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IdScore {
    /// Expert tokens, and how many of them the decoded sequence has at the same position.
    pub tokens: usize,
    pub correct: usize,
    /// The decoded sequence equals the target.
    pub exact: bool,
    /// The first tokens agree.
    pub first: bool,
}

pub fn score_ids(expected: &[i64], decoded: &[i64]) -> IdScore {
    IdScore {
        tokens: expected.len(),
        correct: expected.iter().zip(decoded).filter(|(a, b)| a == b).count(),
        exact: expected == decoded,
        first: !expected.is_empty() && expected.first() == decoded.first(),
    }
}

/// The contents of the `State:`, `Location:` and `Action:` parts of a CoT text (trimmed, up to
/// the next part or `</think>`); `None` for a part that is missing.
pub fn parts(text: &str) -> [Option<String>; 3] {
    let starts: Vec<Option<usize>> = PARTS.iter().map(|p| text.find(&format!("{p}:"))).collect();
    let mut out: [Option<String>; 3] = Default::default();
    for (k, start) in starts.iter().enumerate() {
        let Some(s) = *start else { continue };
        let body = s + PARTS[k].len() + 1;
        let end = starts
            .iter()
            .flatten()
            .copied()
            .filter(|&o| o > s)
            .chain(text[body..].find("</think>").map(|e| body + e))
            .min()
            .unwrap_or(text.len());
        out[k] = Some(text[body..end].trim().to_owned());
    }
    out
}

/// Per-part exact match of a decoded text against the expert's.
pub fn part_matches(expected: &str, decoded: &str) -> [bool; 3] {
    let (e, d) = (parts(expected), parts(decoded));
    [0, 1, 2].map(|k| e[k].is_some() && e[k] == d[k])
}

/// A text with every number replaced by `#`, and the numbers in order. A `-` right before a
/// digit is a sign unless it follows a letter or digit (`sub-task` has no negative number).
pub fn split_numbers(text: &str) -> (String, Vec<f64>) {
    let chars: Vec<char> = text.chars().collect();
    let (mut form, mut numbers) = (String::new(), Vec::new());
    let mut i = 0;
    while i < chars.len() {
        let digit_at = |k: usize| chars.get(k).is_some_and(|c| c.is_ascii_digit());
        let signed =
            chars[i] == '-' && digit_at(i + 1) && (i == 0 || !chars[i - 1].is_ascii_alphanumeric());
        if !(digit_at(i) || signed) {
            form.push(chars[i]);
            i += 1;
            continue;
        }
        let start = i;
        i += 1;
        while i < chars.len() && (chars[i].is_ascii_digit() || (chars[i] == '.' && digit_at(i + 1)))
        {
            i += 1;
        }
        let literal: String = chars[start..i].iter().collect();
        // digits with at most one '.' between digits always parse; keep the text if not
        match literal.parse::<f64>() {
            Ok(v) => {
                form.push('#');
                numbers.push(v);
            }
            Err(_) => form.push_str(&literal),
        }
    }
    (form, numbers)
}

/// The decoded Location part's numbers against the expert's, over one frame.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct NumberErrors {
    /// Numbers compared, the sum of their absolute differences, and how many differ by at most
    /// one step of the CoT's two printed decimals (0.01).
    pub values: usize,
    pub abs_sum: f64,
    pub within_step: usize,
}

impl NumberErrors {
    /// Mean absolute difference (0 when nothing was compared).
    pub fn mean_abs_error(&self) -> f64 {
        if self.values == 0 {
            0.0
        } else {
            self.abs_sum / self.values as f64
        }
    }
}

/// Compares the Location parts when they read the same with every number masked (the same
/// objects, relations and count of values); `None` when they do not or a part is missing.
pub fn location_errors(expected: &str, decoded: &str) -> Option<NumberErrors> {
    let (e, d) = (parts(expected)[1].clone()?, parts(decoded)[1].clone()?);
    let ((e_form, e_num), (d_form, d_num)) = (split_numbers(&e), split_numbers(&d));
    if e_form != d_form {
        return None;
    }
    let diffs = e_num.iter().zip(&d_num).map(|(a, b)| (a - b).abs());
    Some(NumberErrors {
        values: e_num.len(),
        abs_sum: diffs.clone().sum(),
        // 1e-6 absorbs the binary representation of two-decimal values
        within_step: diffs.filter(|&x| x <= 0.01 + 1e-6).count(),
    })
}

/// One frame's decoded CoT against the expert's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCot {
    /// Greedy decoding against the training target (the expert's CoT cut to the training
    /// window, plus the end token) and against the whole expert CoT (+ end token).
    pub window: IdScore,
    pub full: IdScore,
    /// The expert's CoT is longer than the training window.
    pub truncated: bool,
    /// Decoded State / Location / Action text equal to the expert's.
    pub parts: [bool; 3],
    /// The Location part's numbers, when the decoded Location reads like the expert's.
    pub location: Option<NumberErrors>,
    /// Teacher-forced next-token argmax against the training target, and its mean CE.
    pub forced: IdScore,
    pub forced_ce: f64,
    /// Greedy decoding continued after the expert's first token, against the training target.
    pub after_first: IdScore,
}

impl FrameCot {
    /// Scores greedy ids, greedy ids after the expert's first token and teacher-forced argmax
    /// ids against the training target `window` and the whole CoT `full` (ids), and the
    /// decoded text against the expert's by part.
    pub fn score(
        (window, full): (&[i64], &[i64]),
        (expected, decoded): (&str, &str),
        (greedy, after_first): (&[i64], &[i64]),
        forced: (&[i64], f64),
    ) -> Self {
        Self {
            window: score_ids(window, greedy),
            full: score_ids(full, greedy),
            truncated: full.len() > window.len(),
            parts: part_matches(expected, decoded),
            location: location_errors(expected, decoded),
            forced: score_ids(window, forced.0),
            forced_ce: forced.1,
            after_first: score_ids(window, after_first),
        }
    }

    /// Greedy decoding's first token is the expert's (a wrong one derails the rest).
    pub fn first_token(&self) -> bool {
        self.window.first
    }
}

/// Running totals over frames.
#[derive(Debug, Default, Clone)]
pub struct CotTally {
    frames: usize,
    window: (usize, usize, usize),
    full: (usize, usize, usize),
    forced: (usize, usize),
    forced_ce: f64,
    first: usize,
    after_first: (usize, usize),
    parts: [usize; 3],
    parts_present: [usize; 3],
    location_forms: usize,
    location: NumberErrors,
    truncated: usize,
}

impl CotTally {
    /// Adds one frame (`expected` is the expert's text, for which parts it has).
    pub fn add(&mut self, f: &FrameCot, expected: &str) {
        self.frames += 1;
        for (acc, s) in [(&mut self.window, f.window), (&mut self.full, f.full)] {
            acc.0 += s.tokens;
            acc.1 += s.correct;
            acc.2 += usize::from(s.exact);
        }
        self.forced.0 += f.forced.tokens;
        self.forced.1 += f.forced.correct;
        self.forced_ce += f.forced_ce;
        self.first += usize::from(f.first_token());
        self.after_first.0 += f.after_first.tokens;
        self.after_first.1 += f.after_first.correct;
        self.truncated += usize::from(f.truncated);
        for (k, present) in parts(expected).iter().enumerate() {
            self.parts[k] += usize::from(f.parts[k]);
            self.parts_present[k] += usize::from(present.is_some());
        }
        if let Some(n) = f.location {
            self.location_forms += 1;
            self.location.values += n.values;
            self.location.abs_sum += n.abs_sum;
            self.location.within_step += n.within_step;
        }
    }

    pub fn summary(&self, window_tokens: usize) -> CotSummary {
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        CotSummary {
            frames: self.frames,
            window_tokens,
            token_accuracy: ratio(self.window.1, self.window.0),
            exact_match: ratio(self.window.2, self.frames),
            full_token_accuracy: ratio(self.full.1, self.full.0),
            full_exact_match: ratio(self.full.2, self.frames),
            teacher_forced_token_accuracy: ratio(self.forced.1, self.forced.0),
            teacher_forced_ce: if self.frames == 0 {
                0.0
            } else {
                self.forced_ce / self.frames as f64
            },
            first_token_accuracy: ratio(self.first, self.frames),
            after_first_token_accuracy: ratio(self.after_first.1, self.after_first.0),
            mean_expert_tokens: ratio(self.full.0, self.frames),
            frames_truncated: self.truncated,
            part_exact_match: PartMatch {
                state: ratio(self.parts[0], self.parts_present[0]),
                location: ratio(self.parts[1], self.parts_present[1]),
                action: ratio(self.parts[2], self.parts_present[2]),
            },
            location_numbers: LocationNumbers {
                same_form: ratio(self.location_forms, self.parts_present[1]),
                values: self.location.values,
                mean_abs_error: self.location.mean_abs_error(),
                within_step: ratio(self.location.within_step, self.location.values),
            },
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PartMatch {
    pub state: f64,
    pub location: f64,
    pub action: f64,
}

/// The decoded Location's numbers over the frames where it reads like the expert's.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocationNumbers {
    /// Share of frames (with an expert Location) whose decoded Location equals the expert's
    /// with every number masked.
    pub same_form: f64,
    /// Numbers compared on those frames, their mean absolute difference (metres: every
    /// Location number is a coordinate or a distance) and the share within 0.01.
    pub values: usize,
    pub mean_abs_error: f64,
    pub within_step: f64,
}

/// CoT decoding quality over a set of frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CotSummary {
    pub frames: usize,
    /// Tokens of the training target: `max_cot_tokens − 1` CoT tokens plus the end token.
    pub window_tokens: usize,
    /// Position-wise accuracy over the training targets' tokens, and the share of frames whose
    /// decoded sequence equals the training target.
    pub token_accuracy: f64,
    pub exact_match: f64,
    /// The same against the whole expert CoT (+ end token), which may be longer than training saw.
    pub full_token_accuracy: f64,
    pub full_exact_match: f64,
    /// Next-token accuracy over the training targets when the expert's previous tokens are fed
    /// in (no compounding of a first mistake), and the mean CE per frame (L_lin).
    pub teacher_forced_token_accuracy: f64,
    pub teacher_forced_ce: f64,
    /// Frames whose greedy first token is the expert's.
    pub first_token_accuracy: f64,
    /// Position-wise accuracy over the training targets of greedy decoding continued after the
    /// expert's first token (what greedy gives without its first-token error).
    pub after_first_token_accuracy: f64,
    pub mean_expert_tokens: f64,
    /// Frames whose expert CoT is longer than the training window.
    pub frames_truncated: usize,
    /// Decoded part text equal to the expert's (over frames whose expert CoT has the part).
    pub part_exact_match: PartMatch,
    pub location_numbers: LocationNumbers,
}

#[cfg(test)]
mod tests {
    use super::*;

    const COT: &str = "<think>State: sub-task 1/1, reaching. Location: bowl at (0.22, 0.04, 0.00); gripper at (0.18, 0.04, 0.24). Action: move above the bowl.</think>";

    #[test]
    fn token_accuracy_is_position_wise_over_the_expert_tokens() {
        let s = score_ids(&[1, 2, 3, 4], &[1, 9, 3]);
        assert_eq!((s.tokens, s.correct, s.exact, s.first), (4, 2, false, true));
        assert!(!score_ids(&[1], &[]).first);
        assert!(score_ids(&[1, 2], &[1, 2]).exact);
        assert!(
            !score_ids(&[1, 2], &[1, 2, 3]).exact,
            "extra tokens are not exact"
        );
        // a shifted sequence scores by position, not by content
        assert_eq!(score_ids(&[1, 2, 3], &[0, 1, 2, 3]).correct, 0);
    }

    #[test]
    fn parts_split_the_three_sections() {
        let [s, l, a] = parts(COT);
        assert_eq!(s.as_deref(), Some("sub-task 1/1, reaching."));
        assert_eq!(
            l.as_deref(),
            Some("bowl at (0.22, 0.04, 0.00); gripper at (0.18, 0.04, 0.24).")
        );
        assert_eq!(a.as_deref(), Some("move above the bowl."));
        let cut = &COT[..COT.find("Action").unwrap() + 12];
        assert_eq!(parts(cut)[2].as_deref(), Some("move"));
        assert_eq!(parts("no format")[0], None);
    }

    #[test]
    fn numbers_are_masked_with_their_signs() {
        let (form, nums) = split_numbers("sub-task 1/2 at (-0.19, 0.18), 0.22 m; x-1 -.5");
        assert_eq!(form, "sub-task #/# at (#, #), # m; x-# -.#");
        assert_eq!(nums, vec![1.0, 2.0, -0.19, 0.18, 0.22, 1.0, 5.0]);
        assert_eq!(split_numbers("3."), ("#.".to_owned(), vec![3.0]));
    }

    #[test]
    fn location_errors_need_the_same_form() {
        let off = COT.replace("0.22, 0.04", "0.25, 0.05");
        let n = location_errors(COT, &off).unwrap();
        assert_eq!((n.values, n.within_step), (6, 5));
        assert!((n.abs_sum - 0.04).abs() < 1e-9);
        assert_eq!(location_errors(COT, COT).unwrap().abs_sum, 0.0);
        assert_eq!(
            location_errors(COT, &COT.replace("bowl at", "plate at")),
            None
        );
        assert_eq!(location_errors(COT, &COT.replace(", 0.24)", ")")), None);
        assert_eq!(location_errors(COT, "<think>State: x.</think>"), None);
    }

    #[test]
    fn part_matches_and_tally() {
        let other = COT.replace("0.22", "0.21");
        assert_eq!(part_matches(COT, &other), [true, false, true]);
        assert_eq!(part_matches(COT, COT), [true; 3]);
        let mut t = CotTally::default();
        // frame 1: exact in the window, the whole CoT is longer; teacher forcing all right
        let f1 = FrameCot::score(
            (&[1, 2], &[1, 2, 3]),
            (COT, COT),
            (&[1, 2], &[1, 2]),
            (&[1, 2], 0.5),
        );
        assert!(f1.truncated && f1.first_token());
        t.add(&f1, COT);
        // frame 2: first token wrong; teacher forcing half right
        let f2 = FrameCot::score(
            (&[1, 2], &[1, 2]),
            (COT, &other),
            (&[0, 2], &[1, 9]),
            (&[1, 0], 1.5),
        );
        assert!(!f2.truncated && !f2.first_token());
        t.add(&f2, COT);
        let s = t.summary(2);
        assert_eq!(s.frames, 2);
        assert!((s.token_accuracy - 0.75).abs() < 1e-12);
        assert!((s.exact_match - 0.5).abs() < 1e-12);
        assert!((s.full_token_accuracy - 0.6).abs() < 1e-12);
        assert_eq!(s.full_exact_match, 0.0);
        assert_eq!(s.frames_truncated, 1);
        assert_eq!(s.part_exact_match.location, 0.5);
        assert_eq!(s.part_exact_match.state, 1.0);
        assert!((s.teacher_forced_token_accuracy - 0.75).abs() < 1e-12);
        assert!((s.teacher_forced_ce - 1.0).abs() < 1e-12);
        assert_eq!(s.first_token_accuracy, 0.5);
        assert!((s.after_first_token_accuracy - 0.75).abs() < 1e-12);
        // location: frame 1 exact (6 numbers, 0 error), frame 2 one number 0.01 off
        let l = &s.location_numbers;
        assert_eq!((l.same_form, l.values), (1.0, 12));
        assert!((l.mean_abs_error - 0.01 / 12.0).abs() < 1e-9);
        assert_eq!(l.within_step, 1.0);
    }
}
