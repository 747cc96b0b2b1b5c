//! The sensors of a navigation env: egocentric views and binaural spectrograms.
//!
//! [`SensorConfig`] says which sensor fields exist (each switchable: a run that does
//! not use semantic never renders it); [`SensorPool`] keeps, per scene, the renderer,
//! the bounded view cache keyed by (node, heading) and the scene's audio caches, built
//! on first use and shared by every env of a vector env. The rendering itself is in
//! `render`, the acoustics in `audio`.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use serde::{Deserialize, Serialize};

use crate::audio::{AudioCacheStats, AudioCaches, AudioConfig, SceneAudio, SoundSource};
use crate::episode::Episode;
use crate::graph::AgentState;
use crate::obs::{names, DType, FieldSpec};
use crate::render::{CameraConfig, Renderer, ViewCache, ViewMut};
use crate::scene::Scene;
use crate::task::TaskKind;
use crate::{Result, SimError};

/// Which sensors to produce and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// `rgb` u8 H×W×3.
    pub rgb: bool,
    /// `depth` f32 H×W×1, metres / `camera.max_depth`, clipped to [0, 1].
    pub depth: bool,
    /// `semantic` u8 H×W category ids (training only: the ADGenerator's input).
    pub semantic: bool,
    /// `spectrogram` f32 2×65×26 (audio tasks only).
    pub spectrogram: bool,
    pub camera: CameraConfig,
    pub audio: AudioConfig,
    /// Bytes of rendered views kept per scene (views repeat: the agent stands on a node
    /// facing one of 4 headings).
    pub view_cache_bytes: usize,
}

impl Default for SensorConfig {
    /// No sensors: the cheapest observation (graph + task only).
    fn default() -> Self {
        SensorConfig {
            rgb: false,
            depth: false,
            semantic: false,
            spectrogram: false,
            camera: CameraConfig::default(),
            audio: AudioConfig::default(),
            view_cache_bytes: 64 << 20,
        }
    }
}

impl SensorConfig {
    /// Sensors named in a comma-separated list (`rgb,depth,spectrogram`; `none` or empty for none).
    pub fn from_list(list: &str) -> Result<SensorConfig> {
        let mut config = SensorConfig::default();
        for name in list
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty() && *s != "none")
        {
            match name {
                names::RGB => config.rgb = true,
                names::DEPTH => config.depth = true,
                names::SEMANTIC => config.semantic = true,
                names::SPECTROGRAM => config.spectrogram = true,
                other => {
                    return Err(SimError::UnknownName {
                        kind: "sensor",
                        name: other.to_string(),
                        allowed: "rgb, depth, semantic, spectrogram (or none)".to_string(),
                    })
                }
            }
        }
        Ok(config)
    }

    /// The sensors switched on, by name.
    pub fn names(&self) -> Vec<&'static str> {
        [
            (self.rgb, names::RGB),
            (self.depth, names::DEPTH),
            (self.semantic, names::SEMANTIC),
            (self.spectrogram, names::SPECTROGRAM),
        ]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
        .collect()
    }

    pub fn validate(&self) -> Result<()> {
        if self.any_view() {
            self.camera.validate()?;
        }
        if self.spectrogram {
            self.audio.validate()?;
        }
        Ok(())
    }

    /// Whether any camera output is on.
    pub fn any_view(&self) -> bool {
        self.rgb || self.depth || self.semantic
    }

    /// The sensor fields of `task`'s spec.
    pub fn fields(&self, task: TaskKind) -> Vec<FieldSpec> {
        let r = self.camera.resolution as usize;
        let mut fields = Vec::new();
        if self.rgb {
            fields.push(FieldSpec::new(
                names::RGB,
                &[r, r, 3],
                DType::U8,
                false,
                "egocentric colour image",
            ));
        }
        if self.depth {
            fields.push(FieldSpec::new(
                names::DEPTH,
                &[r, r, 1],
                DType::F32,
                false,
                "egocentric depth, metres / max_depth, in [0, 1]",
            ));
        }
        if self.semantic {
            fields.push(FieldSpec::new(
                names::SEMANTIC,
                &[r, r],
                DType::U8,
                true,
                "category id per pixel (0 background, 1..=21 categories); training only",
            ));
        }
        if self.spectrogram && task.is_audio() {
            fields.push(FieldSpec::new(
                names::SPECTROGRAM,
                &[2, 65, 26],
                DType::F32,
                false,
                "binaural log-magnitude spectrogram of the last second (left, right)",
            ));
        }
        fields
    }
}

/// The sensor state of one scene.
#[derive(Debug)]
pub struct SceneSensors {
    pub renderer: Option<Renderer>,
    pub views: ViewCache,
    pub audio: Option<SceneAudio>,
}

impl SceneSensors {
    /// Writes the view of `state` (any output may be left out).
    pub fn view(&self, scene: &Scene, state: AgentState, out: ViewMut<'_>) -> Result<()> {
        match &self.renderer {
            Some(r) => self.views.view(r, &scene.graph, state, out),
            None => Ok(()),
        }
    }

    /// Writes the spectrogram heard in `episode` at step `t`; exactly zero when no
    /// source plays.
    pub fn spectrogram(
        &self,
        scene: &Scene,
        episode: &Episode,
        state: AgentState,
        t: u32,
        out: &mut [f32],
    ) -> Result<()> {
        let Some(audio) = &self.audio else {
            out.fill(0.0);
            return Ok(());
        };
        let mut sources = Vec::with_capacity(2);
        if let Some(s) = &episode.sound {
            if s.duration.is_none_or(|d| t < d) {
                sources.push(SoundSource {
                    node: s.node,
                    category: s.category,
                    clip: s.clip,
                    gain: 1.0,
                });
            }
        }
        if let Some(d) = &episode.distractor {
            sources.push(SoundSource {
                node: d.node,
                category: d.category,
                clip: d.clip,
                gain: 1.0,
            });
        }
        audio.spectrogram(scene, state, &sources, t, sources.is_empty(), out)
    }

    /// Bytes held by this scene's caches.
    pub fn cache_bytes(&self) -> usize {
        self.views.bytes() + self.audio.as_ref().map_or(0, |a| a.cache_bytes())
    }
}

/// Per-scene sensors of a run, built on first use.
pub struct SensorPool {
    config: SensorConfig,
    /// One audio cache budget (`audio.cache_bytes`) shared by every scene.
    audio_caches: Arc<AudioCaches>,
    scenes: RwLock<HashMap<u64, Arc<SceneSensors>>>,
}

impl std::fmt::Debug for SensorPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SensorPool")
            .field("config", &self.config)
            .field("cache_bytes", &self.cache_bytes())
            .finish()
    }
}

impl SensorPool {
    pub fn new(config: SensorConfig) -> Result<SensorPool> {
        config.validate()?;
        Ok(SensorPool {
            audio_caches: AudioCaches::new(config.audio.cache_bytes),
            config,
            scenes: RwLock::new(HashMap::new()),
        })
    }

    pub fn config(&self) -> &SensorConfig {
        &self.config
    }

    /// The sensors of `scene`.
    pub fn get(&self, scene: &Scene) -> Result<Arc<SceneSensors>> {
        if let Some(s) = self
            .scenes
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&scene.seed)
        {
            return Ok(s.clone());
        }
        let renderer = if self.config.any_view() {
            Some(Renderer::new(&scene.house, &self.config.camera)?)
        } else {
            None
        };
        let audio = if self.config.spectrogram {
            Some(SceneAudio::with_caches(
                scene,
                &self.config.audio,
                self.audio_caches.clone(),
            )?)
        } else {
            None
        };
        let sensors = Arc::new(SceneSensors {
            renderer,
            views: ViewCache::new(self.config.view_cache_bytes),
            audio,
        });
        let mut scenes = self.scenes.write().unwrap_or_else(|e| e.into_inner());
        Ok(scenes.entry(scene.seed).or_insert(sensors).clone())
    }

    /// Hits and misses of the view caches of every scene, summed.
    pub fn view_cache_stats(&self) -> (u64, u64) {
        self.scenes
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .map(|s| s.views.stats())
            .fold((0, 0), |(h, m), (sh, sm)| (h + sh, m + sm))
    }

    /// Counters of the audio caches shared by every scene.
    pub fn audio_cache_stats(&self) -> AudioCacheStats {
        self.audio_caches.stats()
    }

    /// Bytes held by the view caches of every scene and the shared audio caches.
    pub fn cache_bytes(&self) -> usize {
        let views: usize = self
            .scenes
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .map(|s| s.views.bytes())
            .sum();
        views + self.audio_caches.bytes()
    }
}
