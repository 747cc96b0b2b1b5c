//! Target `label_request`: a label request as the teacher reads it (decode, the
//! window's check, the ADGenerator's packing).

use std::sync::OnceLock;

use descrl_proto::v1::LabelRequest;
use descrl_teacher::service::window::{self, Packed, WindowSpec};
use prost::Message;

use crate::seeds;

/// What the shipped ADGenerator accepts (`models/adgen-tiny/config.json`).
pub fn adgen_window_spec() -> WindowSpec {
    static SPEC: OnceLock<WindowSpec> = OnceLock::new();
    *SPEC.get_or_init(|| {
        let path = seeds::repo_root().join("models/adgen-tiny/config.json");
        let text = std::fs::read_to_string(&path).expect("the shipped ADGenerator's config");
        let v: serde_json::Value = serde_json::from_str(&text).expect("its config is JSON");
        let model = &v["spec"]["model"];
        WindowSpec {
            resolution: model["frame"]["input_size"].as_u64().expect("input_size") as usize,
            max_frames: model["max_frames"].as_u64().expect("max_frames") as usize,
            num_actions: model["num_actions"].as_u64().expect("num_actions") as usize,
        }
    })
}

/// A label request on the wire, checked as the teacher checks it; a window it
/// accepts must pack into the generator's input tensors with the shapes it promised.
pub fn label_request(data: &[u8]) {
    if let Ok(req) = LabelRequest::decode(data) {
        check_request(&req);
    }
}

/// The teacher's check of a decoded request's window, and the packing of one it
/// accepts.
pub(crate) fn check_request(req: &LabelRequest) {
    let Some(w) = req.window.as_ref() else {
        return;
    };
    let spec = adgen_window_spec();
    match window::decode(w, spec) {
        Ok(w) => {
            let r = spec.resolution;
            assert!(w.frames >= 1 && w.frames <= spec.max_frames);
            assert_eq!(w.rgb.len(), w.frames * r * r * 3);
            assert_eq!(w.depth.len(), w.frames * r * r);
            assert_eq!(w.semantic.len(), w.frames * r * r);
            assert_eq!((w.actions.len(), w.mask.len()), (w.frames, w.frames));
            assert!(w.mask.iter().any(|&m| m));
            assert!(w
                .actions
                .iter()
                .all(|&a| (0..spec.num_actions as i64).contains(&a)));
            let packed = Packed::new(&[&w], tch::Device::Cpu);
            assert_eq!(
                packed.rgb.size(),
                [1, w.frames as i64, r as i64, r as i64, 3]
            );
            assert_eq!(packed.mask.size(), [1, w.frames as i64]);
        }
        Err(e) => assert!(
            e.starts_with("window."),
            "a refusal that names no field: {e}"
        ),
    }
}
