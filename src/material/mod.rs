//! Material maps and photos: decoding, conversion to and from the model's tensors, encoding, label maps, tiling and seam metrics.

pub mod animation;
pub mod appearance;
pub mod chroma;
pub mod convert;
pub mod decode;
pub mod encode;
pub mod error;
pub mod labels;
pub mod quality;
pub mod render;
pub mod seam;
pub mod upscale;

#[cfg(test)]
mod tests;

pub use animation::{encode_apng, encode_webp_animation};
pub use appearance::{
    correct_for_shading, lab_stats, match_albedo, periodic_component, relight_photo,
};
pub use convert::{
    image_tensor, limit_tilt, maps_tensor, renormalize_normals, resize_maps, steepest_tilt,
    upsample2x_circular, validate_inputs, Edge, MapInputs, NormalConvention,
};
pub use decode::{declared_bytes, decode, decode_as, DecodeLimits, RawImage, Sampling};
pub use encode::{encode_maps, encode_rgb_png8, tile2x2, try_encode_rgb_png8, MapFormat};
pub use error::MaterialError;
pub use labels::{erosion_kernel, LabelMap};
pub use seam::{seam_excess, seam_ratio, seam_z};
pub use upscale::{carry_to_input, detail_kept, detail_strength};
