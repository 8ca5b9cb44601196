//! The upload decoders (PNG, JPEG, BMP, OpenEXR) and what the engine does with a decoded image.
#![no_main]

libfuzzer_sys::fuzz_target!(init: material_transfer_fuzz::init(), |data: &[u8]| {
    material_transfer_fuzz::image(data);
});
