//! Target `config`: a run config and its overrides, as a user gives them.

use descrl_rl::RunConfig;

/// A run config as a user writes one: TOML, then (after a line `---`) one
/// `--set` override per line. Refused or accepted, never a panic; an accepted one
/// survives its own round trip.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (toml, sets) = text.split_once("\n---\n").unwrap_or((text, ""));
    let overrides: Vec<String> = sets.lines().map(str::to_string).collect();
    let Ok(c) = RunConfig::from_toml_with(toml, &overrides) else {
        return;
    };
    // Accepted means validated: what the learner writes to config.toml (and hands
    // every actor) must read back as the same config.
    let back = match RunConfig::from_toml(&c.to_toml()) {
        Ok(back) => back,
        Err(e) => panic!("an accepted config does not read back from its own TOML: {e}"),
    };
    assert_eq!(
        back.to_toml(),
        c.to_toml(),
        "a config changed on its round trip"
    );
}
