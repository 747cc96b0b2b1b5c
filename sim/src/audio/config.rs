//! How the simulator's audio is made: the propagation model's constants, the impulse
//! response length, the STFT edge padding and the cache budget.
//!
//! Defaults are documented on each field (and set in one place, `Default`); `validate`
//! checks every field once at start-up. Not here: the sound sources of an episode
//! (that is the task's business) and the clip recipes (`clips`).

use serde::{Deserialize, Serialize};

use super::spectrogram::StftPad;
use crate::{Result, SimError};

/// Audio settings of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AudioConfig {
    /// Bytes a scene's audio caches may hold (default 256 MiB): half for finished
    /// spectrograms, 3/8 for impulse-response spectra, 1/8 for clip-segment spectra.
    /// Scenes built with `SceneAudio::with_caches` share one budget instead.
    pub cache_bytes: usize,
    /// Add the room's reverberation tail (default true).
    pub reverb: bool,
    /// Impulse responses are cut after this long, seconds (default 0.25 s = 4000 taps;
    /// at most 1 s, as the tail of the previous second is all a step hears).
    pub max_ir_seconds: f32,
    /// Speed of sound, m/s (default 343).
    pub speed_of_sound: f32,
    /// Distances below this are taken as this, metres; the gain there is 1 (default 0.5).
    pub min_distance_m: f32,
    /// Head radius for Woodworth's ITD and the head shadow, metres (default 0.0875).
    pub head_radius_m: f32,
    /// Broadband interaural level difference for a source at 90°, dB (default 6).
    pub ild_db: f32,
    /// Brown & Duda head shadow: far ear's highs cut, near ear's boosted (default true).
    pub head_shadow: bool,
    /// Where the ears sit on the head for the head shadow, degrees from straight ahead
    /// (default 90: at the sides, so a source straight behind the listener sounds the
    /// same as one straight ahead). Brown & Duda put them at 100°, a little behind the
    /// head's centre line: then a source behind sounds brighter than the same source in
    /// front, the front/back cue a spherical head gives (tried on the main job: no gain).
    pub ear_azimuth_deg: f32,
    /// Transmission loss per wall on the direct path, dB (default 10).
    pub wall_loss_db: f32,
    /// Cutoff of the one-pole low-pass applied per wall crossed, Hz (default 1200).
    pub wall_lowpass_hz: f32,
    /// Add the indirect path through the doorways when walls block the direct one
    /// (default true).
    pub indirect: bool,
    /// Gain of the indirect path relative to a free path of its length (default 0.5).
    pub indirect_gain: f32,
    /// Cutoff of the indirect path's diffraction low-pass, Hz (default 3000).
    pub indirect_lowpass_hz: f32,
    /// Mean absorption coefficient of the rooms for Sabine's RT60 (default 0.3).
    pub absorption: f32,
    /// Ceiling height for the room volume, metres (default 2.5).
    pub room_height_m: f32,
    /// Reverberant energy in a 4 × 4 m reference room, relative to the direct sound at
    /// `min_distance_m` (default 0.03: about as loud as the direct sound at 1.5 m).
    pub reverb_energy: f32,
    /// Fraction of the reverberant energy that passes each doorway on the route from
    /// the source into the listener's room (default 0.3).
    pub door_coupling: f32,
    /// Cutoff of the reverberation noise's low-pass, Hz (default 4000).
    pub reverb_lowpass_hz: f32,
    /// Edge padding of the STFT (default `reflect`, SoundSpaces' librosa; see
    /// `spectrogram`).
    pub stft_pad: StftPad,
}

impl Default for AudioConfig {
    fn default() -> Self {
        AudioConfig {
            cache_bytes: 256 << 20,
            reverb: true,
            max_ir_seconds: 0.25,
            speed_of_sound: 343.0,
            min_distance_m: 0.5,
            head_radius_m: 0.0875,
            ild_db: 6.0,
            head_shadow: true,
            ear_azimuth_deg: 90.0,
            wall_loss_db: 10.0,
            wall_lowpass_hz: 1200.0,
            indirect: true,
            indirect_gain: 0.5,
            indirect_lowpass_hz: 3000.0,
            absorption: 0.3,
            room_height_m: 2.5,
            reverb_energy: 0.03,
            door_coupling: 0.3,
            reverb_lowpass_hz: 4000.0,
            stft_pad: StftPad::Reflect,
        }
    }
}

impl AudioConfig {
    /// Checks every field; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<()> {
        let in_range = |field: &str, v: f32, lo: f32, hi: f32, allowed: &str| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(SimError::config(field, v, allowed))
            }
        };
        let positive = |field: &str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimError::config(field, v, "must be a finite number > 0"))
            }
        };
        in_range(
            "audio.max_ir_seconds",
            self.max_ir_seconds,
            0.01,
            1.0,
            "must be in [0.01, 1] seconds",
        )?;
        positive("audio.speed_of_sound", self.speed_of_sound)?;
        positive("audio.min_distance_m", self.min_distance_m)?;
        in_range(
            "audio.head_radius_m",
            self.head_radius_m,
            0.0,
            0.5,
            "must be in [0, 0.5] metres",
        )?;
        in_range(
            "audio.ild_db",
            self.ild_db,
            0.0,
            40.0,
            "must be in [0, 40] dB",
        )?;
        in_range(
            "audio.ear_azimuth_deg",
            self.ear_azimuth_deg,
            45.0,
            135.0,
            "must be in [45, 135] degrees from straight ahead (90: ears at the sides)",
        )?;
        in_range(
            "audio.wall_loss_db",
            self.wall_loss_db,
            0.0,
            120.0,
            "must be in [0, 120] dB",
        )?;
        let nyquist = |field: &str, v: f32| {
            in_range(
                field,
                v,
                1.0,
                8000.0,
                "must be a cutoff in [1, 8000] Hz (Nyquist at 16 kHz)",
            )
        };
        nyquist("audio.wall_lowpass_hz", self.wall_lowpass_hz)?;
        nyquist("audio.indirect_lowpass_hz", self.indirect_lowpass_hz)?;
        nyquist("audio.reverb_lowpass_hz", self.reverb_lowpass_hz)?;
        in_range(
            "audio.indirect_gain",
            self.indirect_gain,
            0.0,
            1.0,
            "must be in [0, 1]",
        )?;
        in_range(
            "audio.absorption",
            self.absorption,
            0.01,
            1.0,
            "must be in [0.01, 1]",
        )?;
        positive("audio.room_height_m", self.room_height_m)?;
        in_range(
            "audio.reverb_energy",
            self.reverb_energy,
            0.0,
            10.0,
            "must be in [0, 10]",
        )?;
        in_range(
            "audio.door_coupling",
            self.door_coupling,
            0.0,
            1.0,
            "must be in [0, 1]",
        )?;
        Ok(())
    }

    /// Taps of an impulse response.
    pub fn ir_len(&self) -> usize {
        ((self.max_ir_seconds * super::SAMPLE_RATE as f32).round() as usize).max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        AudioConfig::default().validate().unwrap();
        assert_eq!(AudioConfig::default().ir_len(), 4000);
        let bad = AudioConfig {
            max_ir_seconds: 2.0,
            ..AudioConfig::default()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("audio.max_ir_seconds"), "{err}");
        let bad = AudioConfig {
            wall_lowpass_hz: 9000.0,
            ..AudioConfig::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("Nyquist"));
        let bad = AudioConfig {
            speed_of_sound: f32::NAN,
            ..AudioConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn config_parses_with_defaults_and_rejects_unknown_fields() {
        let c: AudioConfig =
            serde_json::from_str(r#"{"reverb": false, "stft_pad": "constant"}"#).unwrap();
        assert!(!c.reverb);
        assert_eq!(c.stft_pad, StftPad::Constant);
        assert_eq!(c.cache_bytes, AudioConfig::default().cache_bytes);
        assert!(serde_json::from_str::<AudioConfig>(r#"{"reverbb": false}"#).is_err());
    }
}
