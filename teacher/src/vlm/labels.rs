//! From the teacher's answer to the ADPredictor's targets: the text becomes word ids of
//! the project vocabulary (hard targets); the token log-probabilities, when the server
//! gives them, become a distribution over the vocabulary per word (soft targets, for
//! the knowledge distillation of paper §3.4, Hinton et al.).
//!
//! Text → words: lower-cased and split as the speaker's tokenizer does
//! (`descrl_sim::speaker::tokenize`: runs of letters, digits and apostrophes are words;
//! every other non-space character is a token of its own). A word outside the
//! vocabulary becomes `UNK` or is left out (config `unknown_words`); a punctuation mark
//! outside it (quotes, `*`, `!`) is always left out: it is markup, not meaning. An
//! answer with no vocabulary word (punctuation aside) is a failure (`no_known_words`).
//!
//! Tokens → words (sub-word tokens). The server's tokens are sub-word pieces of its own
//! vocabulary (`" kitchen"`, or `" kit"` + `"chen"`). Each of our words is given the
//! distribution of the token it *starts in*, when it starts that token (after the
//! token's leading spaces); this is the first-token approximation p(word) ≈ p(first
//! piece). At that position each alternative of `top_logprobs` is read as a word:
//! - the generated token itself stands for the generated word;
//! - another token stands for the word it spells after lower-casing and leading spaces
//!   (`" Kitchen"` → `kitchen`, `" ,"` → `,`);
//! - a token that ends inside a word that is not in the vocabulary stands for the one
//!   vocabulary word it begins, if exactly one begins with it (`" kitc"` → `kitchen`);
//! - any other alternative (whitespace, a piece that begins many words or none) is
//!   left out.
//!
//! The probabilities of alternatives that stand for the same word are added, the
//! `soft_top_k` most likely words are kept and renormalised to sum to 1. A word that
//! does not start a token (the `"."` of a token `"room."`), or whose token has no
//! alternatives, gets a one-hot target. EOS always has a hard target: servers do not
//! report the end-of-generation token's probability.

use descrl_sim::speaker::{vocabulary, word_id, BOS, EOS, FIRST_WORD_ID, UNK};

use super::config::UnknownWords;
use super::response::TokenLogprob;

/// A label of one window.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// The teacher's answer as it came.
    pub text: String,
    /// Hard targets: `BOS word.. EOS`, not padded, at most `max_label_len` long.
    pub ids: Vec<i64>,
    /// Soft targets, one per word: `soft[i]` is the distribution for `ids[i + 1]`.
    /// `None` when the server gave no log-probabilities (or they did not line up with
    /// the text).
    pub soft: Option<Vec<SoftTarget>>,
    /// Why the server stopped (`stop`, `length`).
    pub finish_reason: Option<String>,
}

/// The teacher's distribution over the vocabulary for one word: ids with their
/// probabilities, most likely first, summing to 1.
#[derive(Debug, Clone, PartialEq)]
pub struct SoftTarget {
    pub ids: Vec<i64>,
    pub probs: Vec<f32>,
    /// True when it came from the server's alternatives; false for a one-hot stand-in.
    pub from_logprobs: bool,
}

impl SoftTarget {
    fn one_hot(id: i64) -> SoftTarget {
        SoftTarget {
            ids: vec![id],
            probs: vec![1.0],
            from_logprobs: false,
        }
    }
}

/// One word of the answer: its id and where it starts in the answer's text (bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Word {
    pub id: i64,
    pub start: usize,
}

/// Why an answer gives no label.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LabelError {
    NoKnownWords,
}

/// The words of `text` in the vocabulary (or UNK), at most `max_words`.
pub fn words(text: &str, unknown: UnknownWords, max_words: usize) -> Result<Vec<Word>, LabelError> {
    let mut out = Vec::new();
    let mut known = false;
    for (start, piece) in split_words(text) {
        let lower = piece.to_lowercase();
        let id = word_id(&lower);
        let punctuation = !piece.chars().any(is_word_char);
        if id == UNK && (punctuation || unknown == UnknownWords::Drop) {
            continue;
        }
        known |= id != UNK && !punctuation;
        if out.len() < max_words {
            out.push(Word { id, start });
        }
    }
    if known {
        Ok(out)
    } else {
        Err(LabelError::NoKnownWords)
    }
}

/// The label of an answer: hard targets from `text`, soft targets from `tokens`.
pub fn label(
    text: &str,
    tokens: Option<&[TokenLogprob]>,
    finish_reason: Option<String>,
    unknown: UnknownWords,
    max_label_len: usize,
    soft_top_k: usize,
) -> Result<Label, LabelError> {
    let words = words(text, unknown, max_label_len.saturating_sub(2))?;
    let mut ids = Vec::with_capacity(words.len() + 2);
    ids.push(BOS);
    ids.extend(words.iter().map(|w| w.id));
    ids.push(EOS);
    let soft = tokens.and_then(|t| soft_targets(text, &words, t, soft_top_k));
    Ok(Label {
        text: text.to_string(),
        ids,
        soft,
        finish_reason,
    })
}

/// Soft targets for `words` (of `text`) from the generated `tokens`; `None` when the
/// tokens do not spell the text.
pub fn soft_targets(
    text: &str,
    words: &[Word],
    tokens: &[TokenLogprob],
    top_k: usize,
) -> Option<Vec<SoftTarget>> {
    // The bytes the tokens spell, and where each token starts.
    let mut stream = Vec::new();
    let mut starts = Vec::with_capacity(tokens.len());
    for t in tokens {
        starts.push(stream.len());
        stream.extend_from_slice(t.token_bytes());
    }
    // Servers may trim the text they return; line the text up inside the stream.
    let core = text.trim();
    let shift = find(&stream, core.as_bytes())? as isize - text.find(core)? as isize;

    let targets = words
        .iter()
        .map(|w| {
            let at = (w.start as isize + shift) as usize;
            let k = starts.partition_point(|&s| s <= at).saturating_sub(1);
            let starts_token = stream[starts[k]..at].iter().all(u8::is_ascii_whitespace);
            if !starts_token || tokens[k].top_logprobs.is_empty() {
                return SoftTarget::one_hot(w.id);
            }
            distribution(w.id, &tokens[k], top_k)
        })
        .collect();
    Some(targets)
}

/// The distribution over vocabulary ids at one generated token (see the module doc).
fn distribution(word: i64, chosen: &TokenLogprob, top_k: usize) -> SoftTarget {
    let chosen_bytes = chosen.token_bytes();
    let mut mass: Vec<(i64, f64)> = Vec::new();
    let mut add = |id: i64, logprob: f64| {
        let p = logprob.exp();
        if !p.is_finite() || p <= 0.0 {
            return;
        }
        match mass.iter_mut().find(|(i, _)| *i == id) {
            Some((_, m)) => *m += p,
            None => mass.push((id, p)),
        }
    };
    let mut saw_chosen = false;
    for alt in &chosen.top_logprobs {
        let bytes = alt.token_bytes();
        if bytes == chosen_bytes {
            saw_chosen = true;
            add(word, alt.logprob);
        } else if let Some(id) = token_word(bytes) {
            add(id, alt.logprob);
        }
    }
    if !saw_chosen {
        add(word, chosen.logprob);
    }
    mass.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    mass.truncate(top_k.max(1));
    let total: f64 = mass.iter().map(|(_, p)| p).sum();
    if mass.is_empty() || total.is_nan() || total <= 0.0 {
        return SoftTarget::one_hot(word);
    }
    SoftTarget {
        ids: mass.iter().map(|(id, _)| *id).collect(),
        probs: mass.iter().map(|(_, p)| (p / total) as f32).collect(),
        from_logprobs: true,
    }
}

/// The vocabulary word an alternative token stands for, if any (see the module doc).
fn token_word(bytes: &[u8]) -> Option<i64> {
    let text = std::str::from_utf8(bytes).ok()?;
    let (_, first) = split_words(text).next()?;
    let lower = first.to_lowercase();
    let id = word_id(&lower);
    if id != UNK {
        return Some(id);
    }
    let is_word = first.chars().all(is_word_char);
    let ends_in_word = text.trim_end().len() == text.len() && text.ends_with(first);
    if is_word && ends_in_word && lower.chars().count() >= 2 {
        unique_word_with_prefix(&lower)
    } else {
        None
    }
}

/// The id of the one vocabulary word that starts with `prefix`, if exactly one does.
fn unique_word_with_prefix(prefix: &str) -> Option<i64> {
    let vocab = vocabulary();
    let from = vocab.partition_point(|w| *w < prefix);
    let mut matching = vocab[from..].iter().take_while(|w| w.starts_with(prefix));
    let first = matching.next()?;
    if matching.next().is_some() {
        return None;
    }
    let index = vocab[from..].iter().position(|w| w == first)? + from;
    Some(FIRST_WORD_ID + index as i64)
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() {
        return Some(0);
    }
    haystack.windows(needle.len()).position(|w| w == needle)
}

fn is_word_char(c: char) -> bool {
    c.is_alphanumeric() || c == '\''
}

/// Words of a text with their byte offsets, split as the speaker's tokenizer splits:
/// maximal runs of letters, digits and apostrophes; every other non-space character is
/// a token of its own.
fn split_words(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let mut at = 0;
    std::iter::from_fn(move || {
        let rest = &text[at..];
        let trimmed = rest.trim_start();
        at += rest.len() - trimmed.len();
        let first = trimmed.chars().next()?;
        let len = if is_word_char(first) {
            trimmed
                .find(|c: char| !is_word_char(c))
                .unwrap_or(trimmed.len())
        } else {
            first.len_utf8()
        };
        let start = at;
        at += len;
        Some((start, &text[start..start + len]))
    })
}

#[cfg(test)]
mod tests {
    use descrl_sim::speaker::tokenize;

    use super::super::response::TopLogprob;
    use super::*;

    fn ids_of(text: &str) -> Vec<i64> {
        label(text, None, None, UnknownWords::Unk, 64, 5)
            .unwrap()
            .ids
    }

    #[test]
    fn words_split_like_the_speaker_tokenizer() {
        let text = "Walk out of the Bedroom, turn left and stop next to the sink.";
        let mut expected = tokenize(text, 64);
        expected.retain(|&id| id != descrl_sim::speaker::PAD);
        assert_eq!(ids_of(text), expected);
    }

    #[test]
    fn unknown_words_become_unk_or_are_dropped_and_markup_is_dropped() {
        let text = "**Walk** past the xylophone!";
        let unk = ids_of(text);
        assert_eq!(
            unk,
            vec![
                BOS,
                word_id("walk"),
                word_id("past"),
                word_id("the"),
                UNK,
                EOS
            ]
        );
        let dropped = label(text, None, None, UnknownWords::Drop, 64, 5)
            .unwrap()
            .ids;
        assert_eq!(
            dropped,
            vec![BOS, word_id("walk"), word_id("past"), word_id("the"), EOS]
        );
    }

    #[test]
    fn a_text_without_known_words_is_refused() {
        for text in ["", "   ", "Xylophone quux!", ". , ."] {
            assert_eq!(
                label(text, None, None, UnknownWords::Unk, 64, 5).unwrap_err(),
                LabelError::NoKnownWords,
                "{text:?}"
            );
        }
    }

    #[test]
    fn long_answers_are_cut_with_eos_last() {
        let ids = label(
            "turn left turn left turn left",
            None,
            None,
            UnknownWords::Unk,
            4,
            5,
        )
        .unwrap()
        .ids;
        assert_eq!(ids, vec![BOS, word_id("turn"), word_id("left"), EOS]);
    }

    fn tok(token: &str, logprob: f64, alts: &[(&str, f64)]) -> TokenLogprob {
        TokenLogprob {
            token: token.into(),
            logprob,
            bytes: None,
            top_logprobs: alts
                .iter()
                .map(|(t, lp)| TopLogprob {
                    token: (*t).into(),
                    logprob: *lp,
                    bytes: None,
                })
                .collect(),
        }
    }

    #[test]
    fn soft_targets_follow_the_alternatives_of_each_words_first_token() {
        let ln = f64::ln;
        // "Turn left into the kitchen." as the tokens Turn| left| into| the| kit|chen|.
        let tokens = vec![
            tok(
                "Turn",
                ln(0.6),
                &[("Turn", ln(0.6)), ("Walk", ln(0.3)), ("\n", ln(0.1))],
            ),
            tok(
                " left",
                ln(0.5),
                &[(" left", ln(0.5)), (" right", ln(0.4)), (" Left", ln(0.1))],
            ),
            tok(" into", ln(0.9), &[(" into", ln(0.9))]),
            tok(" the", ln(1.0), &[]),
            tok(
                " kit",
                ln(0.7),
                &[(" kit", ln(0.7)), (" bedroom", ln(0.2)), (" zzq", ln(0.1))],
            ),
            tok("chen", ln(1.0), &[("chen", ln(1.0))]),
            tok(".", ln(0.8), &[(".", ln(0.8)), (",", ln(0.2))]),
        ];
        let text = "Turn left into the kitchen.";
        let l = label(text, Some(&tokens), None, UnknownWords::Unk, 64, 5).unwrap();
        let soft = l.soft.unwrap();
        assert_eq!(soft.len(), l.ids.len() - 2);

        // "Turn": the newline alternative is left out, 0.6/0.3 renormalised.
        assert_eq!(soft[0].ids, vec![word_id("turn"), word_id("walk")]);
        assert!((soft[0].probs[0] - 2.0 / 3.0).abs() < 1e-6);
        // "left": " Left" adds to left.
        assert_eq!(soft[1].ids, vec![word_id("left"), word_id("right")]);
        assert!((soft[1].probs[0] - 0.6).abs() < 1e-6 && (soft[1].probs[1] - 0.4).abs() < 1e-6);
        // "the": no alternatives → one-hot.
        assert_eq!(soft[3], SoftTarget::one_hot(word_id("the")));
        // "kitchen": its first piece " kit" stands for it; " zzq" begins no word.
        assert_eq!(soft[4].ids, vec![word_id("kitchen"), word_id("bedroom")]);
        assert!((soft[4].probs[0] - 0.7 / 0.9).abs() < 1e-6);
        assert!(soft[4].from_logprobs);
        // ".": starts its own token.
        assert_eq!(soft[5].ids, vec![word_id("."), word_id(",")]);
        for s in &soft {
            let sum: f32 = s.probs.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5);
            assert!(s.probs.windows(2).all(|p| p[0] >= p[1]));
        }
    }

    #[test]
    fn a_word_inside_a_token_is_one_hot_and_top_k_cuts() {
        let ln = f64::ln;
        let tokens = vec![
            tok(
                "Stop",
                ln(0.4),
                &[
                    ("Stop", ln(0.4)),
                    ("Turn", ln(0.3)),
                    ("Walk", ln(0.2)),
                    ("Go", ln(0.1)),
                ],
            ),
            tok(" here.", ln(0.9), &[(" here.", ln(0.9)), (" now", ln(0.1))]),
        ];
        let l = label("Stop here.", Some(&tokens), None, UnknownWords::Unk, 64, 2).unwrap();
        let soft = l.soft.unwrap();
        assert_eq!(soft[0].ids.len(), 2, "top-k = 2");
        assert!((soft[0].probs[0] - 0.4 / 0.7).abs() < 1e-6);
        assert!(soft[1].from_logprobs, "`here` starts its token");
        assert_eq!(soft[2], SoftTarget::one_hot(word_id(".")));
    }

    #[test]
    fn tokens_that_do_not_spell_the_text_give_no_soft_targets() {
        let tokens = vec![tok("Walk", 0.0, &[("Walk", 0.0)])];
        let l = label("Turn left.", Some(&tokens), None, UnknownWords::Unk, 64, 5).unwrap();
        assert!(l.soft.is_none());
        // Leading whitespace trimmed by the server still lines up.
        let tokens = vec![tok(" Turn", 0.0, &[(" Turn", 0.0)]), tok(" left", 0.0, &[])];
        let l = label("Turn left", Some(&tokens), None, UnknownWords::Unk, 64, 5).unwrap();
        assert_eq!(l.soft.unwrap().len(), 2);
    }

    #[test]
    fn prefixes_map_only_when_unique() {
        assert_eq!(unique_word_with_prefix("kitc"), Some(word_id("kitchen")));
        assert_eq!(token_word(b" Kitch"), Some(word_id("kitchen")));
        assert_eq!(token_word(b" zzq"), None);
        assert_eq!(token_word(b"   "), None);
        // "t" begins many words; a one-letter piece is never stretched.
        assert_eq!(token_word(b" t"), None);
    }
}
