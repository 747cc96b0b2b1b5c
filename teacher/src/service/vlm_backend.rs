//! The `vlm` backend: each window goes to an OpenAI-compatible chat-completions
//! endpoint through [`VlmClient`] (its concurrency limit, timeouts, retries and
//! circuit breaker apply), the windows of a batch concurrently.
//!
//! A service window holds RGB, depth and semantic frames. In image mode the RGB frames
//! go as PNG parts; in `scene-text` mode each frame becomes a short account derived
//! from its semantic and depth images: the categories that cover at least 1 % of the
//! view, each with its distance (median depth of its pixels × the camera's
//! `max_depth`) and side (left, ahead or right third of the image), nearest first. The
//! semantic image holds no room types, so the account names none.
//!
//! The answer's words become hard targets in the project vocabulary (BOS dropped:
//! the ADPredictor's targets are `w_1 .. EOS`); with log-probabilities the server's
//! alternatives become soft targets. Failures are per window, counted by reason in
//! `descrl_teacher_vlm_failures_total{reason}`.

use descrl_model::decoding::DecodeStrategy;
use descrl_proto::v1::{Description, SoftTargets, WindowMode};
use descrl_sim::category::Category;
use descrl_sim::graph::Action;
use descrl_sim::render::CameraConfig;
use descrl_transport::tensor;

use super::adgen::Backend;
use super::window::{Window, WindowSpec};
use crate::vlm::{self, InputMode, ObjectInView, SceneFacts, Side, VlmClient, VlmConfig};

/// Objects named per frame, at most.
const MAX_OBJECTS: usize = 4;

pub struct VlmBackend {
    client: VlmClient,
    runtime: tokio::runtime::Runtime,
    resolution: usize,
    max_depth_m: f32,
}

impl VlmBackend {
    /// A client for `config`; frames are `config.frame_height` px square.
    pub fn new(config: VlmConfig) -> anyhow::Result<VlmBackend> {
        if config.frame_height != config.frame_width {
            anyhow::bail!(
                "frames must be square: frame_height {} ≠ frame_width {}",
                config.frame_height,
                config.frame_width
            );
        }
        let resolution = config.frame_height;
        let client = VlmClient::new(config)?;
        Ok(VlmBackend {
            client,
            runtime: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?,
            resolution,
            max_depth_m: CameraConfig::default().max_depth,
        })
    }

    /// The client's view of a service window.
    pub fn to_vlm_window(&self, w: &Window, mode: InputMode) -> Result<vlm::Window, String> {
        let r = w.resolution;
        let px = r * r;
        let mut frames = Vec::with_capacity(w.frames);
        for i in 0..w.frames {
            if !w.mask[i] {
                continue;
            }
            let mut f = vlm::Frame::new(w.rgb[i * px * 3..(i + 1) * px * 3].to_vec(), r, r);
            if mode == InputMode::SceneText {
                f = f.with_scene(scene_facts(
                    &w.semantic[i * px..(i + 1) * px],
                    &w.depth[i * px..(i + 1) * px],
                    r,
                    self.max_depth_m,
                ));
            }
            let a = Action::from_index(w.actions[i], "navigation").map_err(|e| e.to_string())?;
            frames.push(f.with_action(a));
        }
        Ok(match w.mode {
            WindowMode::Future => vlm::Window::future(frames),
            WindowMode::PastFuture => {
                // The actor sends V_{t-k..t} then V_{t+1..}: split at the middle.
                let cut = frames.len().div_ceil(2);
                let future = frames.split_off(cut);
                vlm::Window::past_future(frames, future)
            }
            _ => vlm::Window::past(frames),
        })
    }
}

/// What is in view: categories covering ≥ 1 % of the pixels, nearest first.
pub fn scene_facts(semantic: &[u8], depth: &[f32], r: usize, max_depth_m: f32) -> SceneFacts {
    let mut pixels: Vec<Vec<(usize, f32)>> = vec![Vec::new(); 256];
    for (i, (&s, &d)) in semantic.iter().zip(depth).enumerate() {
        if s > 0 {
            pixels[s as usize].push((i % r, d));
        }
    }
    let least = (r * r).div_ceil(100).max(2);
    let mut objects: Vec<ObjectInView> = Category::all()
        .filter_map(|c| {
            let p = &mut pixels[c.semantic_id() as usize];
            if p.len() < least {
                return None;
            }
            let col = p.iter().map(|&(x, _)| x as f32).sum::<f32>() / p.len() as f32;
            p.sort_by(|a, b| a.1.total_cmp(&b.1));
            let d = p[p.len() / 2].1 * max_depth_m;
            let third = r as f32 / 3.0;
            let side = if col < third {
                Side::Left
            } else if col >= 2.0 * third {
                Side::Right
            } else {
                Side::Ahead
            };
            Some(ObjectInView {
                category: c,
                distance_m: (d * 10.0).round() / 10.0,
                side,
            })
        })
        .collect();
    objects.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
    objects.truncate(MAX_OBJECTS);
    SceneFacts {
        room: None,
        objects,
    }
}

impl Backend for VlmBackend {
    fn spec(&self) -> WindowSpec {
        WindowSpec {
            resolution: self.resolution,
            max_frames: vlm::MAX_WINDOW_FRAMES,
            num_actions: descrl_sim::graph::NUM_ACTIONS,
        }
    }

    fn name(&self) -> String {
        format!("vlm:{}", self.client.config().model)
    }

    fn label(
        &mut self,
        windows: &[&Window],
        _strategy: &DecodeStrategy,
        soft_top_k: usize,
    ) -> anyhow::Result<Vec<Result<Description, String>>> {
        let mode = self.client.config().input_mode;
        let backend = self.name();
        let inputs: Vec<Result<vlm::Window, String>> = windows
            .iter()
            .map(|w| self.to_vlm_window(w, mode))
            .collect();
        let client = self.client.clone();
        let answers = self.runtime.block_on(async move {
            let mut set = tokio::task::JoinSet::new();
            for (i, input) in inputs.into_iter().enumerate() {
                let client = client.clone();
                set.spawn(async move {
                    let r = match input {
                        Ok(w) => client.label(&w).await.map_err(|e| {
                            let reason = e.reason().map_or("invalid_window", |r| r.as_str());
                            metrics::counter!("descrl_teacher_vlm_failures_total", "reason" => reason)
                                .increment(1);
                            e.to_string()
                        }),
                        Err(e) => {
                            metrics::counter!("descrl_teacher_vlm_failures_total", "reason" => "invalid_window")
                                .increment(1);
                            Err(e)
                        }
                    };
                    (i, r)
                });
            }
            let mut out: Vec<Option<Result<vlm::Label, String>>> = Vec::new();
            out.resize_with(set.len(), || None);
            while let Some(joined) = set.join_next().await {
                if let Ok((i, r)) = joined {
                    out[i] = Some(r);
                }
            }
            out
        });
        Ok(answers
            .into_iter()
            .map(|a| {
                let label = a.unwrap_or_else(|| Err("the request task died".into()))?;
                Ok(description(label, soft_top_k, &backend))
            })
            .collect())
    }
}

/// A label as the service's `Description`: `w_1 .. EOS`, soft targets (one per word;
/// EOS gets itself with probability 1) cut to `soft_top_k` and padded with zero
/// probability to a rectangle.
fn description(label: vlm::Label, soft_top_k: usize, backend: &str) -> Description {
    let ids: Vec<i64> = label.ids.iter().skip(1).copied().collect();
    let k = soft_top_k;
    let soft_targets = match &label.soft {
        Some(soft) if k > 0 && soft.len() + 1 == ids.len() => {
            let mut sid = vec![0i64; ids.len() * k];
            let mut sp = vec![0f32; ids.len() * k];
            for (i, t) in soft.iter().enumerate() {
                for (j, (&id, &p)) in t.ids.iter().zip(&t.probs).take(k).enumerate() {
                    sid[i * k + j] = id;
                    sp[i * k + j] = p;
                }
            }
            let last = (ids.len() - 1) * k;
            sid[last] = *ids.last().expect("EOS");
            sp[last] = 1.0;
            Some(SoftTargets {
                ids: tensor::from_i64(&[ids.len(), k], &sid).ok(),
                probs: tensor::from_f32(&[ids.len(), k], &sp).ok(),
            })
        }
        _ => None,
    };
    Description {
        token_ids: ids,
        text: label.text,
        soft_targets,
        backend: backend.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_facts_name_what_covers_the_view_with_side_and_distance() {
        let r = 10;
        let mut semantic = vec![0u8; r * r];
        let mut depth = vec![0.5f32; r * r];
        let bed = Category::from_name("bed").unwrap();
        let chair = Category::from_name("chair").unwrap();
        // A bed on the left three columns, 2 m away; a chair on the right, 1 m.
        for y in 0..r {
            for x in 0..3 {
                semantic[y * r + x] = bed.semantic_id();
                depth[y * r + x] = 0.2;
            }
            for x in 8..10 {
                semantic[y * r + x] = chair.semantic_id();
                depth[y * r + x] = 0.1;
            }
        }
        // One stray pixel of another category is noise (< 1 %... of 100 px: 2 needed).
        semantic[55] = Category::from_name("sofa").unwrap().semantic_id();
        let f = scene_facts(&semantic, &depth, r, 10.0);
        assert_eq!(f.objects.len(), 2, "{f:?}");
        assert_eq!(f.objects[0].category, chair);
        assert_eq!(f.objects[0].side, Side::Right);
        assert!((f.objects[0].distance_m - 1.0).abs() < 1e-4);
        assert_eq!(f.objects[1].category, bed);
        assert_eq!(f.objects[1].side, Side::Left);
        assert!((f.objects[1].distance_m - 2.0).abs() < 1e-4);
    }
}
