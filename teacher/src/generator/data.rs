//! The phase-1 data: the simulator's speaker dataset (oracle paths with R2R-style
//! instructions, docs/ARCHITECTURE.md §4.6) with each state's frame rendered — RGB, depth and the
//! semantic image — and the action taken after it, as the ADGenerator reads them.
//!
//! Samples keep only states, actions and tokens; frames are rendered (as the
//! teacher's [`Window`]s) when a batch is made, through the scene's view cache (a tiny house has a few hundred distinct
//! views, so this is cheap and memory stays small).

use std::sync::Arc;

use descrl_proto::v1::WindowMode;
use descrl_sim::house::HouseConfig;
use descrl_sim::render::View;
use descrl_sim::scene::{Scene, ScenePool};
use descrl_sim::sensors::{SensorConfig, SensorPool};
use descrl_sim::speaker::{self, SpeakerConfig, SpeakerSample};
use descrl_sim::split::Split;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::service::window::{Packed, Window};

/// What a phase-1 split is drawn from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    /// House preset: tiny, small, medium, large.
    pub house: String,
    /// Scenes of the split the samples come from.
    pub scenes: usize,
    pub samples: usize,
    pub seed: u64,
    /// Frame side in pixels (the generator's `frame.input_size`).
    pub resolution: u32,
    pub speaker: SpeakerConfig,
}

/// One training example: a path and its instruction as token ids.
#[derive(Debug, Clone)]
pub struct Example {
    pub sample: SpeakerSample,
    /// `w_1 .. EOS`, PAD-padded to `max_len` (no BOS: the decoder adds it).
    pub tokens: Vec<i64>,
}

/// A split of examples with the scenes and renderers they need.
pub struct Dataset {
    pub split: Split,
    pub examples: Vec<Example>,
    /// Samples left out because their path had more than `max_frames` states.
    pub too_long: usize,
    /// Kept samples whose instruction was cut to `max_len` tokens.
    pub cut: usize,
    scenes: ScenePool,
    sensors: SensorPool,
    resolution: u32,
}

/// A batch in the ADGenerator's layout plus targets.
pub struct Batch {
    pub frames: Packed,
    /// `[B, max_len]` i64.
    pub tokens: Tensor,
}

impl Dataset {
    /// Draws `spec.samples` speaker samples from `split`'s scenes; paths with more than
    /// `max_frames` states are left out (counted in `too_long`).
    pub fn build(
        spec: &DataSpec,
        split: Split,
        max_frames: usize,
        max_len: usize,
    ) -> anyhow::Result<Dataset> {
        let house = HouseConfig::preset(&spec.house).map_err(|e| {
            anyhow::anyhow!(
                "house `{}`: {e} (allowed: tiny, small, medium, large)",
                spec.house
            )
        })?;
        let scenes = ScenePool::new(house)?;
        let samples = speaker::generate(
            &scenes,
            &split.scene_seeds(spec.scenes),
            &spec.speaker,
            spec.samples,
            spec.seed,
        )?;
        let mut sensors = SensorConfig {
            rgb: true,
            depth: true,
            semantic: true,
            ..SensorConfig::default()
        };
        sensors.camera.resolution = spec.resolution;
        let sensors = SensorPool::new(sensors)?;
        let total = samples.len();
        let mut cut = 0;
        let examples: Vec<Example> = samples
            .into_iter()
            .filter(|s| s.states.len() <= max_frames)
            .map(|sample| {
                let mut tokens = speaker::tokenize(&sample.instruction, max_len + 1);
                if tokens.last() == Some(&speaker::EOS) {
                    // Full to the last id: cut unless the sentence ends exactly there.
                    let whole = speaker::tokenize(&sample.instruction, max_len + 2);
                    cut += usize::from(whole[max_len + 1] != speaker::PAD);
                }
                tokens.remove(0); // BOS
                Example { sample, tokens }
            })
            .collect();
        Ok(Dataset {
            split,
            cut,
            too_long: total - examples.len(),
            examples,
            scenes,
            sensors,
            resolution: spec.resolution,
        })
    }

    pub fn len(&self) -> usize {
        self.examples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.examples.is_empty()
    }

    /// The scene of an example.
    pub fn scene(&self, e: &Example) -> anyhow::Result<Arc<Scene>> {
        Ok(self.scenes.get(e.sample.scene_seed)?)
    }

    /// Renders the frames of example `i` as the window a teacher would get.
    pub fn window(&self, i: usize) -> anyhow::Result<Window> {
        let e = &self.examples[i];
        let scene = self.scene(e)?;
        let sensors = self.sensors.get(&scene)?;
        let camera = self.sensors.config().camera.clone();
        let mut view = View::new(&camera);
        let n = e.sample.states.len();
        let px = camera.pixels();
        let mut w = Window {
            frames: n,
            resolution: self.resolution as usize,
            rgb: Vec::with_capacity(n * px * 3),
            depth: Vec::with_capacity(n * px),
            semantic: Vec::with_capacity(n * px),
            actions: e.sample.actions.iter().map(|&a| a as i64).collect(),
            mask: vec![true; n],
            mode: WindowMode::Past,
            frame_keys: Vec::new(),
            key: 0,
        };
        for &state in &e.sample.states {
            sensors.view(&scene, state, view.as_mut())?;
            w.rgb.extend_from_slice(&view.rgb);
            w.depth.extend_from_slice(&view.depth);
            w.semantic.extend_from_slice(&view.semantic);
        }
        Ok(w)
    }

    /// Renders examples `idx` into one batch on `device`, padded to the longest path.
    pub fn batch(&self, idx: &[usize], device: Device) -> anyhow::Result<Batch> {
        let windows: Vec<Window> = idx
            .iter()
            .map(|&i| self.window(i))
            .collect::<anyhow::Result<_>>()?;
        let refs: Vec<&Window> = windows.iter().collect();
        let tokens: Vec<i64> = idx
            .iter()
            .flat_map(|&i| self.examples[i].tokens.iter().copied())
            .collect();
        Ok(Batch {
            frames: Packed::new(&refs, device),
            tokens: Tensor::from_slice(&tokens)
                .view([idx.len() as i64, -1])
                .to_device(device),
        })
    }
}
