//! Checking and unpacking an `ObservationWindow` for the ADGenerator: the frames
//! `rgb` u8 [W, R, R, 3], `depth` f32 [W, R, R, 1] (or [W, R, R]), `semantic` u8
//! [W, R, R], `actions` i64 [W], optional `frame_mask` u8 [W]; 1 ≤ W ≤ the model's
//! `max_frames`, R its frame size, every action in `0..num_actions`. Every refusal names the field, what was sent and
//! what is allowed.

use descrl_model::ad_generator::FrameWindow;
use descrl_proto::v1::{Dtype, NamedTensor, ObservationWindow, Tensor as PbTensor, WindowMode};
use descrl_sim::obs::names;
use descrl_transport::tensor;
use tch::{Device, Tensor};

/// What the backend accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    pub resolution: usize,
    pub max_frames: usize,
    /// Every action must lie in `0..num_actions`.
    pub num_actions: usize,
}

/// A checked window, plain data.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub frames: usize,
    pub resolution: usize,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub semantic: Vec<u8>,
    pub actions: Vec<i64>,
    pub mask: Vec<bool>,
    pub mode: WindowMode,
    /// One key per frame: xxh3-128 of its rgb, depth and semantic bytes (what the frame
    /// CNN's features depend on; the backend caches them under it). Empty for a window
    /// built without [`Window::keyed`]: then nothing about it is cached.
    pub frame_keys: Vec<u128>,
    /// xxh3-128 of the frame keys, actions, mask and mode: the answer cache's key.
    pub key: u128,
}

impl Window {
    /// The window with its content keys computed (for windows built in the process
    /// rather than decoded from a request, which [`decode`] keys).
    pub fn keyed(mut self) -> Window {
        let depth: Vec<u8> = self.depth.iter().flat_map(|v| v.to_le_bytes()).collect();
        (self.frame_keys, self.key) = content_keys(
            self.frames,
            &self.rgb,
            &depth,
            &self.semantic,
            &self.actions,
            &self.mask,
            self.mode,
        );
        self
    }
}

/// A window's content keys from its bytes (depth as little-endian f32): one per frame,
/// and one for the whole window (frame keys, actions, mask, mode).
pub fn content_keys(
    frames: usize,
    rgb: &[u8],
    depth: &[u8],
    semantic: &[u8],
    actions: &[i64],
    mask: &[bool],
    mode: WindowMode,
) -> (Vec<u128>, u128) {
    use xxhash_rust::xxh3::Xxh3;
    let n = frames.max(1);
    let (r, d, s) = (rgb.len() / n, depth.len() / n, semantic.len() / n);
    let frame_keys: Vec<u128> = (0..frames)
        .map(|i| {
            let mut h = Xxh3::new();
            h.update(&rgb[i * r..(i + 1) * r]);
            h.update(&depth[i * d..(i + 1) * d]);
            h.update(&semantic[i * s..(i + 1) * s]);
            h.digest128()
        })
        .collect();
    let mut h = Xxh3::new();
    for k in &frame_keys {
        h.update(&k.to_le_bytes());
    }
    for a in actions {
        h.update(&a.to_le_bytes());
    }
    h.update(&mask.iter().map(|&m| m as u8).collect::<Vec<u8>>());
    h.update(&(mode as i32).to_le_bytes());
    (frame_keys, h.digest128())
}

fn dtype_name(raw: i32) -> &'static str {
    match Dtype::try_from(raw) {
        Ok(Dtype::U8) => "u8",
        Ok(Dtype::F32) => "f32",
        Ok(Dtype::I64) => "i64",
        _ => "unspecified",
    }
}

fn describe(t: &PbTensor) -> String {
    format!("{} {:?}", dtype_name(t.dtype), t.shape)
}

fn field<'a>(frames: &'a [NamedTensor], name: &str) -> Result<&'a PbTensor, String> {
    let mut found = frames.iter().filter(|f| f.name == name);
    let t = found
        .next()
        .ok_or_else(|| {
            let sent: Vec<&str> = frames.iter().map(|f| f.name.as_str()).collect();
            format!("window.frames: no `{name}` (sent {sent:?}; needed: rgb, depth, semantic)")
        })?
        .tensor
        .as_ref()
        .ok_or_else(|| format!("window.frames.{name}: no tensor"))?;
    if found.next().is_some() {
        return Err(format!("window.frames: `{name}` appears twice"));
    }
    Ok(t)
}

fn check(
    t: &PbTensor,
    name: &str,
    dtype: Dtype,
    shapes: &[Vec<u64>],
    allowed: &str,
) -> Result<(), String> {
    if t.dtype != dtype as i32 || !shapes.contains(&t.shape) {
        return Err(format!("{name}: got {}, expected {allowed}", describe(t)));
    }
    let size = match dtype {
        Dtype::U8 => 1,
        Dtype::F32 => 4,
        _ => 8,
    };
    let want = t.shape.iter().product::<u64>() as usize * size;
    if t.bytes.len() != want {
        return Err(format!(
            "{name}: {} bytes for shape {:?}, expected {want}",
            t.bytes.len(),
            t.shape
        ));
    }
    Ok(())
}

/// Checks `w` against `spec` and unpacks it.
pub fn decode(w: &ObservationWindow, spec: WindowSpec) -> Result<Window, String> {
    let rgb = field(&w.frames, names::RGB)?;
    let n = rgb.shape.first().copied().unwrap_or(0) as usize;
    if n == 0 || n > spec.max_frames {
        return Err(format!(
            "window.frames.rgb: {n} frames; allowed 1..={} (the generator's max_frames)",
            spec.max_frames
        ));
    }
    let (w_, r) = (n as u64, spec.resolution as u64);
    let res = spec.resolution;
    check(
        rgb,
        "window.frames.rgb",
        Dtype::U8,
        &[vec![w_, r, r, 3]],
        &format!("u8 [{n}, {res}, {res}, 3]"),
    )?;
    let depth = field(&w.frames, names::DEPTH)?;
    check(
        depth,
        "window.frames.depth",
        Dtype::F32,
        &[vec![w_, r, r, 1], vec![w_, r, r]],
        &format!("f32 [{n}, {res}, {res}, 1] (as many frames as rgb)"),
    )?;
    let semantic = field(&w.frames, names::SEMANTIC)?;
    check(
        semantic,
        "window.frames.semantic",
        Dtype::U8,
        &[vec![w_, r, r]],
        &format!("u8 [{n}, {res}, {res}]"),
    )?;
    let actions = w
        .actions
        .as_ref()
        .ok_or("window.actions: missing (i64 [W], the action taken at each frame)")?;
    check(
        actions,
        "window.actions",
        Dtype::I64,
        &[vec![w_]],
        &format!("i64 [{n}]"),
    )?;
    let mask = match &w.frame_mask {
        None => vec![true; n],
        Some(m) => {
            check(
                m,
                "window.frame_mask",
                Dtype::U8,
                &[vec![w_]],
                &format!("u8 [{n}]"),
            )?;
            m.bytes.iter().map(|&b| b != 0).collect()
        }
    };
    if !mask.iter().any(|&m| m) {
        return Err("window.frame_mask: every frame is padding; at least one must be real".into());
    }
    let mode = WindowMode::try_from(w.mode).unwrap_or(WindowMode::Unspecified);
    if mode == WindowMode::Unspecified {
        return Err(format!(
            "window.mode: {} is not a mode; allowed PAST (1), FUTURE (2), PAST_FUTURE (3)",
            w.mode
        ));
    }
    let depth_v = tensor::to_f32(depth, "window.frames.depth").map_err(|e| e.to_string())?;
    if let Some(i) = depth_v.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "window.frames.depth: element {i} is {}; depth must be finite",
            depth_v[i]
        ));
    }
    let actions_v = tensor::to_i64(actions, "window.actions").map_err(|e| e.to_string())?;
    if let Some(i) = actions_v
        .iter()
        .position(|&a| a < 0 || a >= spec.num_actions as i64)
    {
        return Err(format!(
            "window.actions: element {i} is {}; allowed 0..{} (the action taken at each frame)",
            actions_v[i], spec.num_actions
        ));
    }
    let (frame_keys, key) = content_keys(
        n,
        &rgb.bytes,
        &depth.bytes,
        &semantic.bytes,
        &actions_v,
        &mask,
        mode,
    );
    Ok(Window {
        frames: n,
        resolution: res,
        rgb: rgb.bytes.to_vec(),
        depth: depth_v,
        semantic: semantic.bytes.to_vec(),
        actions: actions_v,
        mask,
        mode,
        frame_keys,
        key,
    })
}

pub use descrl_transport::tensor::observation_window as encode;

/// Windows stacked into the ADGenerator's layout on `device`, padded to the longest
/// with the mask false after each window's frames.
pub struct Packed {
    /// u8 `[B, T, R, R, 3]`.
    pub rgb: Tensor,
    /// f32 `[B, T, R, R, 1]`.
    pub depth: Tensor,
    /// u8 `[B, T, R, R]`.
    pub semantic: Tensor,
    /// i64 `[B, T]`.
    pub actions: Tensor,
    /// bool `[B, T]`.
    pub mask: Tensor,
}

impl Packed {
    pub fn new(windows: &[&Window], device: Device) -> Packed {
        let b = windows.len();
        let t = windows.iter().map(|w| w.frames).max().unwrap_or(1).max(1);
        let r = windows.first().map_or(1, |w| w.resolution);
        let px = r * r;
        let mut rgb = vec![0u8; b * t * px * 3];
        let mut depth = vec![0f32; b * t * px];
        let mut semantic = vec![0u8; b * t * px];
        let mut actions = vec![0i64; b * t];
        let mut mask = vec![false; b * t];
        for (i, w) in windows.iter().enumerate() {
            let k = i * t;
            rgb[k * px * 3..(k + w.frames) * px * 3].copy_from_slice(&w.rgb);
            depth[k * px..(k + w.frames) * px].copy_from_slice(&w.depth);
            semantic[k * px..(k + w.frames) * px].copy_from_slice(&w.semantic);
            actions[k..k + w.frames].copy_from_slice(&w.actions);
            mask[k..k + w.frames].copy_from_slice(&w.mask);
        }
        let (b, t, r) = (b as i64, t as i64, r as i64);
        Packed {
            rgb: Tensor::from_slice(&rgb)
                .view([b, t, r, r, 3])
                .to_device(device),
            depth: Tensor::from_slice(&depth)
                .view([b, t, r, r, 1])
                .to_device(device),
            semantic: Tensor::from_slice(&semantic)
                .view([b, t, r, r])
                .to_device(device),
            actions: Tensor::from_slice(&actions).view([b, t]).to_device(device),
            mask: Tensor::from_slice(&mask).view([b, t]).to_device(device),
        }
    }

    /// The ADGenerator's view of the batch.
    pub fn window(&self) -> FrameWindow<'_> {
        FrameWindow {
            rgb: &self.rgb,
            depth: &self.depth,
            semantic: &self.semantic,
            actions: &self.actions,
            mask: &self.mask,
        }
    }
}
