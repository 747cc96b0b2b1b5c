//! The ADGenerator, phase 1 (paper §3.1): data from the simulator's speaker dataset,
//! teacher-forced training, held-out evaluation (CE, token accuracy, BLEU-4), and the
//! checkpoint the teacher serves from.

pub mod bleu;
pub mod data;
pub mod train;
