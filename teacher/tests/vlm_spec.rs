//! The VLM backend's request bodies against `CreateChatCompletionRequest` of the
//! OpenAI OpenAPI spec. The spec is read where the project's shared files keep it
//! (`../shared/specs/openai-openapi.yaml` beside the repository, or the file named by
//! `DESCRL_OPENAI_SPEC`); it is never copied into the project. Where it is absent the
//! tests say so and pass without checking.

mod common;

use std::path::PathBuf;
use std::sync::OnceLock;

use descrl_teacher::vlm::{build_request, InputMode, VlmConfig};
use jsonschema::Validator;
use serde_json::{json, Value};

const SCHEMA: &str = "CreateChatCompletionRequest";

fn spec_path() -> PathBuf {
    match std::env::var_os("DESCRL_OPENAI_SPEC") {
        Some(path) => PathBuf::from(path),
        None => {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/specs/openai-openapi.yaml")
        }
    }
}

/// The validator of `CreateChatCompletionRequest`, or `None` (said once) when the spec
/// is not on this machine.
fn validator() -> Option<&'static Validator> {
    static VALIDATOR: OnceLock<Option<Validator>> = OnceLock::new();
    VALIDATOR
        .get_or_init(|| {
            let path = spec_path();
            let Ok(text) = std::fs::read_to_string(&path) else {
                eprintln!(
                    "SKIPPED: the OpenAI OpenAPI spec is not at {} (set DESCRL_OPENAI_SPEC \
                     to its path); request bodies are not validated",
                    path.display()
                );
                return None;
            };
            // The whole document has integer keys (response codes) that JSON cannot
            // hold; only the schemas are needed.
            let text = widen_huge_integers(&text);
            let spec: serde_yaml::Value = serde_yaml::from_str(&text).expect("the spec is YAML");
            let schemas = &spec["components"]["schemas"];
            assert!(schemas.get(SCHEMA).is_some(), "the spec has {SCHEMA}");
            let schemas: Value = serde_json::to_value(schemas).expect("schemas as JSON");
            // OpenAPI 3.1 schemas are JSON Schema 2020-12; refs are `#/components/...`.
            let root = json!({
                "$schema": "https://json-schema.org/draft/2020-12/schema",
                "$ref": format!("#/components/schemas/{SCHEMA}"),
                "components": { "schemas": schemas },
            });
            Some(jsonschema::validator_for(&root).expect("the schema compiles"))
        })
        .as_ref()
}

/// The spec writes `seed`'s bounds as integers beyond 64 bits, which the YAML reader
/// refuses; written as floats (`…000.0`) they mean the same to the validator.
fn widen_huge_integers(text: &str) -> String {
    let mut out = String::with_capacity(text.len() + 64);
    for line in text.lines() {
        let value = line.rsplit_once(": ").map(|(_, v)| v.trim());
        let huge = value.is_some_and(|v| {
            let digits = v.strip_prefix('-').unwrap_or(v);
            !digits.is_empty()
                && digits.bytes().all(|b| b.is_ascii_digit())
                && v.parse::<i64>().is_err()
                && v.parse::<u64>().is_err()
        });
        out.push_str(line);
        if huge {
            out.push_str(".0");
        }
        out.push('\n');
    }
    out
}

fn errors(validator: &Validator, body: &Value) -> Vec<String> {
    validator
        .iter_errors(body)
        .map(|e| format!("{} at {}", e, e.instance_path()))
        .collect()
}

fn config(mode: InputMode, logprobs: bool) -> VlmConfig {
    VlmConfig {
        input_mode: mode,
        logprobs,
        top_logprobs: 20,
        image_detail: (mode == InputMode::Images).then(|| "low".to_string()),
        frame_height: common::H,
        frame_width: common::W,
        ..VlmConfig::new("http://127.0.0.1:8080/v1", "qwen2.5-vl-7b-instruct")
    }
}

fn check_mode(mode: InputMode) {
    let Some(validator) = validator() else { return };
    for logprobs in [true, false] {
        for window in common::windows() {
            let body =
                serde_json::to_value(build_request(&config(mode, logprobs), &window).unwrap())
                    .unwrap();
            let errs = errors(validator, &body);
            assert!(
                errs.is_empty(),
                "{mode:?} {:?} body (logprobs {logprobs}) is not a valid {SCHEMA}: {errs:#?}",
                window.variant
            );
        }
    }
}

#[test]
fn image_mode_bodies_are_valid_create_chat_completion_requests() {
    check_mode(InputMode::Images);
}

#[test]
fn scene_text_mode_bodies_are_valid_create_chat_completion_requests() {
    check_mode(InputMode::SceneText);
}

/// The validator really checks: bodies that break the spec are refused.
#[test]
fn the_validator_refuses_bodies_that_break_the_spec() {
    let Some(validator) = validator() else { return };
    let window = &common::windows()[0];
    let good =
        serde_json::to_value(build_request(&config(InputMode::Images, true), window).unwrap())
            .unwrap();
    assert!(errors(validator, &good).is_empty());
    type Breakage = fn(&mut Value);
    let breakages: [(&str, Breakage); 4] = [
        ("top_logprobs above 20", |b| b["top_logprobs"] = json!(21)),
        ("no messages", |b| b["messages"] = json!([])),
        ("an unknown role", |b| {
            b["messages"][0]["role"] = json!("robot")
        }),
        ("an image part without a URL", |b| {
            b["messages"][0]["content"][1]["image_url"] = json!({"detail": "low"})
        }),
    ];
    for (what, breakage) in breakages {
        let mut bad = good.clone();
        breakage(&mut bad);
        assert!(
            !errors(validator, &bad).is_empty(),
            "a body with {what} should not validate"
        );
    }
}
