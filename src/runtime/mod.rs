//! ONNX Runtime: library discovery, the model bundle and its manifest, graph sessions.
pub mod bundle;
pub mod ort_env;
pub mod session;

pub use bundle::{Bundle, GraphInfo, SlotInfo};
pub use session::{check_device, Device, GraphSession, Input, Outputs, SessionTuning};
