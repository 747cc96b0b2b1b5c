//! The chat-completions answer, read leniently: only what a label needs
//! (`choices[0].message.content`, `choices[0].logprobs.content`, `finish_reason`) must
//! be there. Real servers differ from the OpenAI spec in small ways (llama.cpp's omits
//! the nullable `refusal` fields the spec marks required; it adds an `id` to each
//! log-probability entry), so nothing else is insisted on and unknown fields are
//! ignored.

use serde::Deserialize;

/// A `CreateChatCompletionResponse`, the parts this backend reads.
#[derive(Debug, Clone, Deserialize)]
pub struct ChatResponse {
    #[serde(default)]
    pub model: Option<String>,
    #[serde(default)]
    pub choices: Vec<Choice>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Choice {
    #[serde(default)]
    pub message: Option<ResponseMessage>,
    #[serde(default)]
    pub finish_reason: Option<String>,
    #[serde(default)]
    pub logprobs: Option<ChoiceLogprobs>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ResponseMessage {
    #[serde(default)]
    pub content: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ChoiceLogprobs {
    #[serde(default)]
    pub content: Option<Vec<TokenLogprob>>,
}

/// One generated token with its log-probability and the most likely alternatives.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TokenLogprob {
    pub token: String,
    pub logprob: f64,
    /// The token's UTF-8 bytes; a token may hold part of a character, which `token`
    /// (a string) cannot show.
    #[serde(default)]
    pub bytes: Option<Vec<u8>>,
    #[serde(default)]
    pub top_logprobs: Vec<TopLogprob>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TopLogprob {
    pub token: String,
    pub logprob: f64,
    #[serde(default)]
    pub bytes: Option<Vec<u8>>,
}

impl TokenLogprob {
    pub fn token_bytes(&self) -> &[u8] {
        self.bytes.as_deref().unwrap_or(self.token.as_bytes())
    }
}

impl TopLogprob {
    pub fn token_bytes(&self) -> &[u8] {
        self.bytes.as_deref().unwrap_or(self.token.as_bytes())
    }
}

/// What a label is made from: the first choice's text and, if given, its tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub text: String,
    pub tokens: Option<Vec<TokenLogprob>>,
    pub finish_reason: Option<String>,
}

/// Why a 2xx body gave no [`Answer`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BodyError {
    /// Not JSON at all (a proxy's HTML page, a cut-off body).
    NonJson,
    /// JSON, but not a chat completion with a text: what is missing or wrong.
    Bad(String),
}

/// Reads a chat-completions response body (the bytes of a 2xx answer) into its
/// [`Answer`]. Whatever the bytes, this returns; it never panics.
pub fn parse_body(bytes: &[u8]) -> Result<Answer, BodyError> {
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|_| BodyError::NonJson)?;
    let response: ChatResponse =
        serde_json::from_value(value).map_err(|e| BodyError::Bad(e.to_string()))?;
    response.into_answer().map_err(BodyError::Bad)
}

impl ChatResponse {
    /// The first choice's text and log-probabilities; an error message when the answer
    /// has no choice or no text.
    pub fn into_answer(self) -> Result<Answer, String> {
        let Some(choice) = self.choices.into_iter().next() else {
            return Err("no `choices`".to_string());
        };
        let Some(text) = choice.message.and_then(|m| m.content) else {
            return Err("`choices[0].message.content` is missing or null".to_string());
        };
        Ok(Answer {
            text,
            tokens: choice
                .logprobs
                .and_then(|l| l.content)
                .filter(|c| !c.is_empty()),
            finish_reason: choice.finish_reason,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_llama_server_answer_without_refusal_fields_is_read() {
        let body = r#"{"choices":[{"finish_reason":"stop","index":0,
            "message":{"role":"assistant","content":"Turn left."},
            "logprobs":{"content":[{"id":26122,"token":"Turn","bytes":[84,117,114,110],
              "logprob":-0.5,"top_logprobs":[{"id":26122,"token":"Turn","bytes":[84,117,114,110],"logprob":-0.5}]}]}}],
            "created":1,"model":"gemma","object":"chat.completion",
            "usage":{"completion_tokens":3,"prompt_tokens":10,"total_tokens":13}}"#;
        let r: ChatResponse = serde_json::from_str(body).unwrap();
        let a = r.into_answer().unwrap();
        assert_eq!(a.text, "Turn left.");
        let tokens = a.tokens.unwrap();
        assert_eq!(tokens[0].token_bytes(), b"Turn");
        assert_eq!(tokens[0].top_logprobs.len(), 1);
        assert_eq!(a.finish_reason.as_deref(), Some("stop"));
    }

    #[test]
    fn an_answer_without_text_is_an_error() {
        let r: ChatResponse = serde_json::from_str(r#"{"choices":[]}"#).unwrap();
        assert!(r.into_answer().unwrap_err().contains("choices"));
        let r: ChatResponse =
            serde_json::from_str(r#"{"choices":[{"message":{"content":null}}]}"#).unwrap();
        assert!(r.into_answer().unwrap_err().contains("content"));
    }
}
