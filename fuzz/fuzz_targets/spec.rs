//! The job spec parser and its resolution against the tiny bundle's defaults.
#![no_main]

libfuzzer_sys::fuzz_target!(init: material_transfer_fuzz::init(), |data: &[u8]| {
    material_transfer_fuzz::spec(data);
});
