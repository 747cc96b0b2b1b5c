//! Sound propagation from a source node to the listener's two ears.
//!
//! For one (listener node, source node) pair, [`paths`] finds what reaches the
//! listener, as SoundSpaces' ray-traced room impulse responses would hold it:
//! - the **direct path**: 1/r attenuation (r at least `min_distance_m`), delay r / c,
//!   and for each wall it crosses (`House::walls_crossed`) a transmission loss and a
//!   one-pole low-pass;
//! - an **indirect path** through the doorways, present when walls block the direct
//!   path: its length is the geodesic distance (`GoalDistances` of the source node), it
//!   is attenuated by that length and weighted by how much the walls block, low-passed
//!   once (diffraction), and arrives from the direction of the route's first leg — the
//!   farthest node of the shortest route the listener still sees, which for a straight
//!   start is the first step's direction;
//! - a **reverberation tail**: exponentially decaying, low-passed noise whose decay
//!   time is Sabine's RT60 of the listener's room (so it grows with the room), whose
//!   energy falls with the room's absorption area and, slowly, with the route length,
//!   and which is decorrelated between the ears (a diffuse field: no direction).
//!
//! [`render_brir`] turns the paths into a binaural room impulse response for one
//! heading: each arrival's azimuth relative to the heading gives the interaural time
//! difference (Woodworth: `a/c·(θ + sin θ)` on the lateral angle θ), a broadband
//! interaural level difference, and Brown & Duda's one-pole head-shadow shelf per ear
//! (highs boosted up to +6 dB at the near ear, cut down to −20 dB at the far ear).
//! Delays are fractional (windowed sinc). The response is truncated to
//! `max_ir_seconds` with a short fade-out. Nothing here convolves or caches.

use std::f32::consts::PI;

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use super::config::AudioConfig;
use super::spectrogram::SAMPLE_RATE;
use crate::graph::UNREACHABLE;
use crate::rng::{mix_seed, SimRng};
use crate::scene::{GoalDistances, Scene};

/// Half-width of the fractional-delay kernel, taps.
const SINC_HALF: i64 = 16;
/// Brown & Duda's head-shadow constants: least high-frequency gain and its angle.
const SHADOW_ALPHA_MIN: f32 = 0.1;
const SHADOW_THETA_MIN: f32 = 5.0 * PI / 6.0;
/// Reference room for the reverberant level: 4 m × 4 m × 2.5 m.
const REF_ROOM_SURFACE_M2: f32 = 2.0 * (16.0 + 10.0 + 10.0);
/// Reverberation starts this long after the first arrival (early reflections).
const REVERB_PREDELAY_S: f32 = 0.004;
/// The reverberation fades in over this long, so that it does not click.
const REVERB_FADE_IN_S: f32 = 0.002;
/// Length of the fade-out at the truncated end of a response.
const TAIL_FADE_S: f32 = 0.016;

/// One path of sound to the listener's head centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrival {
    /// Path length, metres (the delay is `length_m / c`).
    pub length_m: f32,
    /// Amplitude gain (before the binaural cues).
    pub gain: f32,
    /// Direction the sound comes from: bearing of the source side, radians clockwise
    /// from north (`None`: the source is at the listener; no direction).
    pub bearing: Option<f32>,
    /// One-pole low-pass stages (walls crossed, diffraction) and their cutoff.
    pub lowpass_stages: u32,
    pub lowpass_hz: f32,
}

/// The reverberation tail of the listener's room.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reverb {
    pub onset_s: f32,
    pub rt60_s: f32,
    /// Energy of the whole (untruncated) tail, per ear.
    pub energy: f32,
    /// Seed of the room's noise (per scene and room).
    pub seed: u64,
}

/// Everything that travels from one source node to one listener node.
#[derive(Debug, Clone, PartialEq)]
pub struct Paths {
    pub direct: Arrival,
    pub indirect: Option<Arrival>,
    pub reverb: Option<Reverb>,
    /// Walls on the straight line between the two nodes.
    pub walls: u32,
}

/// Sabine's reverberation time of a `w` × `d` × `h` metre room with mean absorption
/// `alpha`: `0.161·V / (α·S)`, clamped to [0.1, 3] s.
pub fn sabine_rt60(w: f32, d: f32, h: f32, alpha: f32) -> f32 {
    let volume = w * d * h;
    let surface = 2.0 * (w * d + w * h + d * h);
    (0.161 * volume / (alpha * surface)).clamp(0.1, 3.0)
}

/// Bearing (radians clockwise from north) of `to` seen from `from`; y grows south.
fn bearing(from: [f32; 2], to: [f32; 2]) -> f32 {
    (to[0] - from[0]).atan2(from[1] - to[1])
}

/// The paths from `source` to `listener` (node ids, checked by the caller).
pub fn paths(scene: &Scene, listener: u32, source: u32, config: &AudioConfig) -> Paths {
    let graph = &scene.graph;
    let p = graph.position(listener);
    let q = graph.position(source);
    let r = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt();
    let walls = if listener == source {
        0
    } else {
        scene.house.walls_crossed(p, q)
    };
    let transmission = 10f32.powf(-config.wall_loss_db / 20.0).powi(walls as i32);
    let falloff = |len: f32| config.min_distance_m / len.max(config.min_distance_m);
    let direct = Arrival {
        length_m: r,
        gain: falloff(r) * transmission,
        bearing: (listener != source).then(|| bearing(p, q)),
        lowpass_stages: walls,
        lowpass_hz: config.wall_lowpass_hz,
    };

    let dist = scene.distances(&[source]);
    let moves = dist.moves[listener as usize];
    let geodesic = if moves == UNREACHABLE {
        r
    } else {
        moves as f32 * graph.spacing
    };
    let (seen, doorways) = route(scene, &dist, listener);
    let indirect =
        (config.indirect && walls > 0 && moves != UNREACHABLE && moves > 0).then(|| Arrival {
            length_m: geodesic,
            gain: falloff(geodesic) * config.indirect_gain * (1.0 - transmission),
            bearing: Some(bearing(p, graph.position(seen))),
            lowpass_stages: 1,
            lowpass_hz: config.indirect_lowpass_hz,
        });

    let reverb = config.reverb.then(|| {
        let (x, y) = graph.cell(listener);
        let room = scene.house.room_of_cell(x, y);
        let s = scene.house.spacing;
        let (w, d, h) = (
            room.rect.width() as f32 * s,
            room.rect.height() as f32 * s,
            config.room_height_m,
        );
        let surface = 2.0 * (w * d + w * h + d * h);
        let first = indirect.map_or(r, |a| a.length_m.min(r));
        Reverb {
            onset_s: first / config.speed_of_sound + REVERB_PREDELAY_S,
            rt60_s: sabine_rt60(w, d, h, config.absorption),
            // Diffuse energy ∝ 1 / absorption area (Sabine), falling slowly (∝ 1/ℓ)
            // with the route length beyond 2 m, and by `door_coupling` for each
            // doorway the sound passes on its way into the listener's room.
            energy: config.reverb_energy
                * (REF_ROOM_SURFACE_M2 / surface)
                * (2.0 / geodesic.max(2.0))
                * config.door_coupling.powi(doorways as i32),
            seed: mix_seed(scene.seed, 0x7265_7665_7262 ^ room.id as u64),
        }
    });
    Paths {
        direct,
        indirect,
        reverb,
        walls,
    }
}

/// Follows the shortest route (`GoalDistances` of the source) from `listener` to the
/// source: the last node of its first leg that the listener still sees (where the
/// sound leaves sight, so where it comes from), and the number of room changes
/// (doorways) on the whole route. Ties go straight on, then to the lowest heading.
fn route(scene: &Scene, dist: &GoalDistances, listener: u32) -> (u32, u32) {
    let graph = &scene.graph;
    let p = graph.position(listener);
    let room_of = |n: u32| {
        let (x, y) = graph.cell(n);
        scene.house.room_at(x, y)
    };
    let (mut node, mut seen, mut in_sight) = (listener, listener, true);
    let mut doorways = 0;
    let mut heading = None;
    // Bounded by the route length; `moves` drops by one each step.
    while dist.moves[node as usize] > 0 && dist.moves[node as usize] != UNREACHABLE {
        let d = dist.moves[node as usize];
        let better = |h: u8| {
            graph
                .neighbour(node, h)
                .filter(|&m| dist.moves[m as usize] + 1 == d)
        };
        let step = heading
            .and_then(|h| better(h).map(|m| (h, m)))
            .or_else(|| (0..4u8).find_map(|h| better(h).map(|m| (h, m))));
        let Some((h, next)) = step else { break };
        doorways += (room_of(next) != room_of(node)) as u32;
        heading = Some(h);
        node = next;
        in_sight = in_sight && scene.house.walls_crossed(p, graph.position(node)) == 0;
        if in_sight {
            seen = node;
        }
    }
    (seen, doorways)
}

/// Azimuth of a bearing relative to a heading, in (−π, π]; positive to the right.
fn azimuth(bearing: f32, heading: u8) -> f32 {
    let mut a = bearing - heading as f32 * (PI / 2.0);
    while a > PI {
        a -= 2.0 * PI;
    }
    while a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// Woodworth's interaural time difference, seconds, for azimuth `az`.
pub fn woodworth_itd(az: f32, head_radius_m: f32, speed_of_sound: f32) -> f32 {
    let lateral = az.sin().abs().min(1.0).asin();
    head_radius_m / speed_of_sound * (lateral + lateral.sin())
}

/// A filtered impulse's tail is cut where it falls below this fraction of its peak:
/// below f32 resolution of the response, and it keeps the decaying filter state out of
/// denormal numbers (which are a hundred times slower).
const TAIL_CUT: f32 = 1e-8;

/// In-place one-pole low-pass `y = (1 − a)·x + a·y₋₁` over `buf`, whose samples from
/// `active` on are zero; returns the new end of the non-zero part.
fn one_pole(buf: &mut [f32], active: usize, cutoff_hz: f32) -> usize {
    let a = (-2.0 * PI * cutoff_hz / SAMPLE_RATE as f32).exp();
    let (mut y, mut peak) = (0.0f32, 0.0f32);
    for (n, v) in buf.iter_mut().enumerate() {
        y = (1.0 - a) * *v + a * y;
        peak = peak.max(y.abs());
        if n >= active && y.abs() <= TAIL_CUT * peak {
            return n;
        }
        *v = y;
    }
    buf.len()
}

/// Brown & Duda's head shadow for an ear: `(1 + α s/2ω₀) / (1 + s/2ω₀)`, ω₀ = c / a,
/// by the bilinear transform; `alpha` is the gain at high frequencies.
/// Samples of `buf` from `active` on are zero; returns the new end of the non-zero part.
fn head_shadow(
    buf: &mut [f32],
    active: usize,
    alpha: f32,
    head_radius_m: f32,
    speed_of_sound: f32,
) -> usize {
    let beta_k = 2.0 * SAMPLE_RATE as f32 * head_radius_m / (2.0 * speed_of_sound);
    let a0 = 1.0 + beta_k;
    let (b0, b1, a1) = (
        (1.0 + alpha * beta_k) / a0,
        (1.0 - alpha * beta_k) / a0,
        (1.0 - beta_k) / a0,
    );
    let (mut x1, mut y1, mut peak) = (0.0f32, 0.0f32, 0.0f32);
    for (n, v) in buf.iter_mut().enumerate() {
        let y = b0 * *v + b1 * x1 - a1 * y1;
        peak = peak.max(y.abs());
        if n > active && y.abs() <= TAIL_CUT * peak {
            return n;
        }
        x1 = *v;
        y1 = y;
        *v = y;
    }
    buf.len()
}

/// High-frequency gain α(θ) of the head shadow, θ the angle between the source and the
/// ear's axis (0 = straight at the ear).
fn shadow_alpha(theta: f32) -> f32 {
    (1.0 + SHADOW_ALPHA_MIN / 2.0)
        + (1.0 - SHADOW_ALPHA_MIN / 2.0) * (theta / SHADOW_THETA_MIN * PI).cos()
}

/// Adds a windowed-sinc impulse of `amp` at fractional sample `delay` to `buf`;
/// returns the taps written, `first..end` (or `None` if it falls outside).
fn add_impulse(buf: &mut [f32], delay: f32, amp: f32) -> Option<(usize, usize)> {
    let centre = delay.floor() as i64;
    let first = (centre - SINC_HALF + 1).max(0);
    let last = (centre + SINC_HALF).min(buf.len() as i64 - 1);
    if first > last {
        return None;
    }
    for n in first..=last {
        let x = n as f32 - delay;
        let sinc = if x.abs() < 1e-6 {
            1.0
        } else {
            (PI * x).sin() / (PI * x)
        };
        let window = 0.5 * (1.0 + (PI * x / (SINC_HALF as f32 + 1.0)).cos());
        buf[n as usize] += amp * sinc * window;
    }
    Some((first as usize, last as usize + 1))
}

/// Writes the binaural room impulse response of `paths` for `heading` into
/// `out[0]` (left ear) and `out[1]` (right ear), both of the same length;
/// `tmp` is scratch of that length.
pub fn render_brir(
    paths: &Paths,
    heading: u8,
    config: &AudioConfig,
    out: [&mut [f32]; 2],
    tmp: &mut [f32],
) {
    let noise = paths
        .reverb
        .map(|rev| [0, 1].map(|ear| reverb_noise(rev.seed, ear, tmp.len(), config)));
    let noise = noise.as_ref().map(|[l, r]| [&l[..], &r[..]]);
    render_brir_with_noise(paths, heading, config, out, tmp, noise);
}

/// The reverberation noise of one ear of a room (seed `seed`): Gaussian noise through
/// a one-pole low-pass, `len` samples from the tail's onset on (the tail's envelope
/// and level are applied later). It depends on the room only, so callers of
/// [`render_brir_with_noise`] draw it once per room.
pub fn reverb_noise(seed: u64, ear: u64, len: usize, config: &AudioConfig) -> Vec<f32> {
    let mut rng = SimRng::seed_from_u64(mix_seed(seed, ear));
    let a = (-2.0 * PI * config.reverb_lowpass_hz / SAMPLE_RATE as f32).exp();
    let mut y = 0.0f32;
    (0..len)
        .map(|_| {
            let x: f32 = StandardNormal.sample(&mut rng);
            y = (1.0 - a) * x + a * y;
            y
        })
        .collect()
}

/// [`render_brir`] with the reverberation noise of the listener's room given
/// (`noise[ear]` = [`reverb_noise`] of `paths.reverb`'s seed, at least as long as the
/// response; `None` when `paths.reverb` is `None`): the same response, without
/// drawing the noise again.
pub fn render_brir_with_noise(
    paths: &Paths,
    heading: u8,
    config: &AudioConfig,
    out: [&mut [f32]; 2],
    tmp: &mut [f32],
    noise: Option<[&[f32]; 2]>,
) {
    let len = tmp.len();
    let c = config.speed_of_sound;
    let sr = SAMPLE_RATE as f32;
    for (ear, buf) in out.into_iter().enumerate() {
        buf.fill(0.0);
        // -1 for the left ear, +1 for the right.
        let side = if ear == 0 { -1.0f32 } else { 1.0 };
        for arrival in std::iter::once(&paths.direct).chain(paths.indirect.as_ref()) {
            let az = arrival.bearing.map_or(0.0, |b| azimuth(b, heading));
            let lateral = if arrival.bearing.is_some() {
                az.sin()
            } else {
                0.0
            };
            let itd = woodworth_itd(az, config.head_radius_m, c);
            // The near ear hears it itd/2 before the head centre, the far ear after.
            let delay = arrival.length_m / c - side * lateral.signum() * itd / 2.0;
            let ild = 10f32.powf(side * lateral * config.ild_db / 40.0);
            tmp.fill(0.0);
            let Some((first, end)) = add_impulse(tmp, delay * sr, arrival.gain * ild) else {
                continue;
            };
            let window = &mut tmp[first..];
            let mut active = end - first;
            for _ in 0..arrival.lowpass_stages {
                active = one_pole(window, active, arrival.lowpass_hz);
            }
            if config.head_shadow && arrival.bearing.is_some() {
                let theta = az - side * config.ear_azimuth_deg.to_radians();
                let alpha = shadow_alpha(azimuth(theta, 0).abs());
                active = head_shadow(window, active, alpha, config.head_radius_m, c);
            }
            for (o, t) in buf[first..first + active].iter_mut().zip(&window[..active]) {
                *o += t;
            }
        }
        if let (Some(rev), Some(noise)) = (paths.reverb, noise) {
            add_reverb(buf, &rev, noise[ear], config);
        }
        // Truncation: fade the last few milliseconds to zero.
        let fade = ((TAIL_FADE_S * sr) as usize).min(len);
        for i in 0..fade {
            let w = 0.5 * (1.0 + (PI * (i + 1) as f32 / fade as f32).cos());
            buf[len - fade + i] *= w;
        }
    }
}

fn add_reverb(buf: &mut [f32], rev: &Reverb, noise: &[f32], config: &AudioConfig) {
    let sr = SAMPLE_RATE as f32;
    let onset = (rev.onset_s * sr) as usize;
    if onset >= buf.len() || rev.energy <= 0.0 {
        return;
    }
    // The noise has unit variance after its low-pass: a one-pole filter leaves
    // variance (1 − a) / (1 + a), which `unit` undoes.
    let a = (-2.0 * PI * config.reverb_lowpass_hz / sr).exp();
    let unit = ((1.0 + a) / (1.0 - a)).sqrt();
    // Energy of exp(−6.91 n / (RT60·sr)) squared, summed to infinity.
    let decay = 6.907_755 / (rev.rt60_s * sr);
    let sum_env2 = 1.0 / (1.0 - (-2.0 * decay).exp());
    let amp = (rev.energy / sum_env2).sqrt() * unit;
    let fade_in = (REVERB_FADE_IN_S * sr).max(1.0);
    let step = (-decay).exp();
    let mut env = amp;
    for (i, (v, &y)) in buf[onset..].iter_mut().zip(noise).enumerate() {
        *v += env * (i as f32 / fade_in).min(1.0) * y;
        env *= step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::HouseConfig;

    fn energy(x: &[f32]) -> f32 {
        x.iter().map(|v| v * v).sum()
    }

    #[test]
    fn woodworth_itd_is_zero_ahead_and_largest_at_the_side() {
        let (a, c) = (0.0875, 343.0);
        assert!(woodworth_itd(0.0, a, c).abs() < 1e-9);
        let side = woodworth_itd(PI / 2.0, a, c);
        assert!((side - a / c * (PI / 2.0 + 1.0)).abs() < 1e-7, "{side}");
        assert!((side - 0.000656).abs() < 1e-5);
        // Front/back symmetric, monotone in between.
        assert!((woodworth_itd(PI / 3.0, a, c) - woodworth_itd(2.0 * PI / 3.0, a, c)).abs() < 1e-7);
        assert!(woodworth_itd(PI / 6.0, a, c) < woodworth_itd(PI / 3.0, a, c));
    }

    #[test]
    fn rt60_grows_with_room_size() {
        let small = sabine_rt60(3.0, 3.0, 2.5, 0.3);
        let large = sabine_rt60(8.0, 7.0, 2.5, 0.3);
        assert!(small < large, "{small} {large}");
        assert!((0.15..0.4).contains(&small), "{small}");
    }

    #[test]
    fn brir_cues_point_to_the_source_and_flip_when_turning_around() {
        let scene = Scene::generate(&HouseConfig::default(), 5).unwrap();
        let config = AudioConfig {
            reverb: false,
            ..AudioConfig::default()
        };
        let g = &scene.graph;
        // A listener with a free neighbour cell 2 east: a source due east, no wall.
        let (listener, source) = g
            .nodes()
            .find_map(|n| {
                let m = g.neighbour(n, 1).and_then(|m| g.neighbour(m, 1))?;
                (scene.house.walls_crossed(g.position(n), g.position(m)) == 0).then_some((n, m))
            })
            .unwrap();
        let p = paths(&scene, listener, source, &config);
        assert_eq!(p.walls, 0);
        assert!(p.indirect.is_none(), "no indirect path in line of sight");
        let len = 2048;
        let (mut l, mut r, mut tmp) = (vec![0.0; len], vec![0.0; len], vec![0.0; len]);
        // Facing north, the source is to the right: right ear louder and earlier.
        render_brir(&p, 0, &config, [&mut l, &mut r], &mut tmp);
        assert!(energy(&r) > 2.0 * energy(&l));
        let peak = |x: &[f32]| {
            (0..x.len())
                .max_by(|&a, &b| x[a].abs().total_cmp(&x[b].abs()))
                .unwrap()
        };
        let direct = (2.0 / 343.0 * SAMPLE_RATE as f32) as usize;
        assert!(peak(&r) < peak(&l), "the near ear hears it first");
        assert!(peak(&r).abs_diff(direct) <= 8 && peak(&l).abs_diff(direct) <= 8);
        // Facing south, it is to the left.
        render_brir(&p, 2, &config, [&mut l, &mut r], &mut tmp);
        assert!(energy(&l) > 2.0 * energy(&r));
        // Facing east (straight at it): the ears agree.
        render_brir(&p, 1, &config, [&mut l, &mut r], &mut tmp);
        assert!((energy(&l) / energy(&r) - 1.0).abs() < 1e-3);
        let front = [energy(&l), energy(&r)];
        // Facing west (back to it): with the ears at the sides (the default) the head is
        // front/back symmetric, so it sounds as it did from in front.
        render_brir(&p, 3, &config, [&mut l, &mut r], &mut tmp);
        for (back, front) in [energy(&l), energy(&r)].into_iter().zip(front) {
            assert!((back / front - 1.0).abs() < 1e-3, "{back} vs {front}");
        }
        // With Brown & Duda's ears at ±100° the source behind is nearer each ear's axis
        // than from in front, so both ears hear more of its highs: a front/back cue.
        let behind_ears = AudioConfig {
            ear_azimuth_deg: 100.0,
            ..config.clone()
        };
        render_brir(&p, 1, &behind_ears, [&mut l, &mut r], &mut tmp);
        let front = [energy(&l), energy(&r)];
        render_brir(&p, 3, &behind_ears, [&mut l, &mut r], &mut tmp);
        assert!((energy(&l) / energy(&r) - 1.0).abs() < 1e-3);
        for (back, front) in [energy(&l), energy(&r)].into_iter().zip(front) {
            assert!(back > 1.1 * front, "front/back cue: {back} vs {front}");
        }
    }

    #[test]
    fn walls_attenuate_and_open_an_indirect_path_from_the_route_direction() {
        let scene = Scene::generate(&HouseConfig::default(), 2).unwrap();
        let config = AudioConfig::default();
        let g = &scene.graph;
        let mut checked = 0;
        for listener in g.nodes().step_by(7) {
            for source in g.nodes().step_by(11) {
                let p = paths(&scene, listener, source, &config);
                let geodesic = scene.distances(&[source]).geodesic(listener);
                if p.walls == 0 {
                    assert!(p.indirect.is_none());
                    continue;
                }
                let ind = p
                    .indirect
                    .expect("occluded sources are heard around the walls");
                assert_eq!(ind.length_m, geodesic);
                assert!(ind.length_m >= p.direct.length_m - 1e-4);
                let open = config.min_distance_m / p.direct.length_m.max(config.min_distance_m);
                assert!(p.direct.gain < open, "a wall attenuates");
                // It comes from a node of the route that is closer to the source
                // and that the listener sees (the route's first leg).
                let dist = scene.distances(&[source]);
                let b = ind.bearing.unwrap();
                let p0 = g.position(listener);
                let ok = g.nodes().any(|m| {
                    dist.moves[m as usize] < dist.moves[listener as usize]
                        && scene.house.walls_crossed(p0, g.position(m)) == 0
                        && (bearing(p0, g.position(m)) - b).abs() < 1e-5
                });
                assert!(ok, "indirect arrival from the route's first leg");
                // Reverberant energy from another room loses `door_coupling` per doorway.
                let open_doors = AudioConfig {
                    door_coupling: 1.0,
                    ..config.clone()
                };
                let room = |n: u32| {
                    let (x, y) = g.cell(n);
                    scene.house.room_at(x, y)
                };
                let coupled = paths(&scene, listener, source, &open_doors)
                    .reverb
                    .unwrap()
                    .energy;
                let e = p.reverb.unwrap().energy;
                if room(listener) != room(source) {
                    assert!(
                        e <= config.door_coupling * coupled * 1.0001,
                        "{e} vs {coupled}"
                    );
                } else {
                    assert_eq!(e, coupled);
                }
                checked += 1;
            }
        }
        assert!(checked > 20, "enough occluded pairs ({checked})");
    }

    #[test]
    fn reverb_tail_decays_and_lasts_longer_in_bigger_rooms() {
        let config = AudioConfig::default();
        let render = |rt60: f32| {
            let p = Paths {
                direct: Arrival {
                    length_m: 1.0,
                    gain: 0.0,
                    bearing: None,
                    lowpass_stages: 0,
                    lowpass_hz: 1000.0,
                },
                indirect: None,
                reverb: Some(Reverb {
                    onset_s: 0.0,
                    rt60_s: rt60,
                    energy: 0.05,
                    seed: 1,
                }),
                walls: 0,
            };
            let len = 8000;
            let (mut l, mut r, mut tmp) = (vec![0.0; len], vec![0.0; len], vec![0.0; len]);
            render_brir(&p, 0, &config, [&mut l, &mut r], &mut tmp);
            (l, r)
        };
        let (l, r) = render(0.3);
        assert!(
            energy(&l[..2000]) > 10.0 * energy(&l[4000..6000]),
            "it decays"
        );
        assert_ne!(l, r, "the ears hear decorrelated tails");
        let (long, _) = render(0.8);
        let late = |x: &[f32]| energy(&x[4000..6000]) / energy(&x[..2000]);
        assert!(late(&long) > 3.0 * late(&l), "a bigger room rings longer");
    }
}
