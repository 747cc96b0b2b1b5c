//! Corpus BLEU-4 (Papineni et al., 2002) over token sequences, one reference per
//! hypothesis: clipped n-gram precisions for n = 1..4 summed over the corpus, their
//! geometric mean, and the brevity penalty exp(1 - r/c) when the hypotheses are
//! shorter than the references. No smoothing: a corpus with no matching 4-gram scores
//! 0, as in the original definition (and NLTK's `corpus_bleu` without smoothing).

use std::collections::HashMap;

/// Clipped matches and totals per n-gram order, summed over a corpus.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BleuStats {
    pub matches: [u64; 4],
    pub totals: [u64; 4],
    pub hyp_len: u64,
    pub ref_len: u64,
}

impl BleuStats {
    /// Adds one hypothesis with its reference.
    pub fn add<T: Eq + std::hash::Hash + Clone>(&mut self, hyp: &[T], reference: &[T]) {
        self.hyp_len += hyp.len() as u64;
        self.ref_len += reference.len() as u64;
        for n in 1..=4 {
            let r = ngrams(reference, n);
            let h = ngrams(hyp, n);
            self.totals[n - 1] += hyp.len().saturating_sub(n - 1) as u64;
            self.matches[n - 1] += h
                .iter()
                .map(|(g, c)| (*c).min(r.get(g).copied().unwrap_or(0)))
                .sum::<u64>();
        }
    }

    /// The n-gram precision of order `n` (1..=4), 0 when there is no n-gram.
    pub fn precision(&self, n: usize) -> f64 {
        if self.totals[n - 1] == 0 {
            0.0
        } else {
            self.matches[n - 1] as f64 / self.totals[n - 1] as f64
        }
    }

    /// BLEU-4 in [0, 1].
    pub fn bleu(&self) -> f64 {
        if self.hyp_len == 0 || (1..=4).any(|n| self.matches[n - 1] == 0) {
            return 0.0;
        }
        let log_p: f64 = (1..=4).map(|n| self.precision(n).ln()).sum::<f64>() / 4.0;
        let (c, r) = (self.hyp_len as f64, self.ref_len as f64);
        let bp = if c < r { (1.0 - r / c).exp() } else { 1.0 };
        bp * log_p.exp()
    }
}

fn ngrams<T: Eq + std::hash::Hash + Clone>(seq: &[T], n: usize) -> HashMap<Vec<T>, u64> {
    let mut m = HashMap::new();
    if seq.len() >= n {
        for w in seq.windows(n) {
            *m.entry(w.to_vec()).or_insert(0) += 1;
        }
    }
    m
}

/// Corpus BLEU-4 of `(hypothesis, reference)` pairs.
pub fn corpus_bleu<T: Eq + std::hash::Hash + Clone>(pairs: &[(Vec<T>, Vec<T>)]) -> f64 {
    let mut s = BleuStats::default();
    for (h, r) in pairs {
        s.add(h, r);
    }
    s.bleu()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(s: &str) -> Vec<String> {
        s.split_whitespace().map(str::to_string).collect()
    }

    #[test]
    fn identical_sentences_score_one() {
        let s = words("walk out of the bedroom and stop next to the sink .");
        assert!((corpus_bleu(&[(s.clone(), s)]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn no_shared_four_gram_scores_zero() {
        let h = words("turn left and stop");
        let r = words("stop and turn left now");
        assert_eq!(corpus_bleu(&[(h, r)]), 0.0);
    }

    #[test]
    fn clipping_counts_a_repeated_word_once_per_reference_use() {
        // Papineni's example: "the the the the the the the" vs "the cat is on the mat".
        let mut s = BleuStats::default();
        s.add(
            &words("the the the the the the the"),
            &words("the cat is on the mat"),
        );
        assert_eq!(s.matches[0], 2);
        assert_eq!(s.totals[0], 7);
    }

    /// Values from NLTK 3.9's `corpus_bleu` (no smoothing) on the same token lists.
    #[test]
    fn matches_nltk_on_a_small_corpus() {
        let pairs = vec![
            (
                words("walk out of the bedroom , turn left and stop next to the sink ."),
                words("walk out of the bedroom , turn right and stop next to the sink in the kitchen ."),
            ),
            (
                words("go straight past the sofa and stop in the living room ."),
                words("go straight past the sofa and wait in the living room ."),
            ),
        ];
        let mut s = BleuStats::default();
        for (h, r) in &pairs {
            s.add(h, r);
        }
        assert_eq!(s.matches, [25, 20, 16, 12]);
        assert_eq!(s.totals, [27, 25, 23, 21]);
        assert_eq!((s.hyp_len, s.ref_len), (27, 30));
        let expected = 0.659_174_107_631_521_8;
        assert!(
            (s.bleu() - expected).abs() < 1e-9,
            "bleu {} vs NLTK {expected}",
            s.bleu()
        );
    }
}
