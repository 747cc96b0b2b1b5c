//! `descrl-fuzz-seeds --out DIR`: writes each fuzz target's seed inputs (made from real
//! messages, see the library's `seeds` module) to `DIR/<target>/seed-<i>`, the corpus
//! folders `scripts/fuzz` hands libFuzzer. Existing files are left as they are.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use descrl_fuzz_harness::{seeds, TARGETS};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = match args.as_slice() {
        [flag, dir] if flag == "--out" => PathBuf::from(dir),
        _ => bail!("usage: descrl-fuzz-seeds --out DIR"),
    };
    for target in TARGETS {
        let dir = out.join(target);
        std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
        let inputs = seeds::inputs(target)?;
        for (i, input) in inputs.iter().enumerate() {
            let path = dir.join(format!("seed-{i}"));
            if !path.exists() {
                std::fs::write(&path, input).with_context(|| format!("{}", path.display()))?;
            }
        }
        println!("{target}: {} seeds in {}", inputs.len(), dir.display());
    }
    Ok(())
}
