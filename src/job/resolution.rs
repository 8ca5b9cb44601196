//! Which size a job returns its maps at: the uploaded maps' own (the largest of them), up to the
//! server's limit, or a smaller size the spec asks for. The optimisation itself runs at the
//! working resolution (the refinement's or the generator's); the engine carries its result to
//! the output size.

use std::collections::BTreeMap;

use super::spec::SpecError;

/// The largest output side unless the server is started with another `--max-output-resolution`.
pub const DEFAULT_MAX_OUTPUT: u32 = 2048;
/// The largest `--max-output-resolution` a server accepts: a 4096 px job holds about 0.6 GiB per
/// copy of its maps in f32, and the step that makes full resolution holds a few copies.
pub const MAX_OUTPUT_LIMIT: u32 = 4096;
/// The smallest output a spec may ask for.
pub const MIN_OUTPUT: u32 = 16;

/// A job's sizes, as stored with its spec.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sizes {
    /// Side of the returned maps.
    pub output: u32,
    /// The uploaded maps whose size differs from the output's, resampled to it.
    pub resampled: Vec<String>,
}

/// The output side for maps of `map_sizes` (name -> width, height; empty when only photos were
/// uploaded), the spec's `outputs.resolution` and the server's `max_output`. Without maps the
/// output is the working resolution: there is nothing larger to keep.
pub fn output_sizes(
    map_sizes: &BTreeMap<String, (u32, u32)>,
    asked: Option<u32>,
    working: u32,
    max_output: u32,
) -> Result<Sizes, SpecError> {
    let largest = map_sizes.values().map(|&(w, h)| w.max(h)).max();
    let native = largest.map_or(working, |side| side.min(max_output));
    let output = match asked {
        None => native,
        Some(r) if (MIN_OUTPUT..=native).contains(&r) => r,
        Some(r) => {
            let why = match largest {
                Some(side) if side > max_output => format!(
                    "the maps are {side} px, which this server returns at {max_output} px at most (--max-output-resolution)"
                ),
                Some(side) => format!("the maps are {side} px; a job returns them at that size or smaller"),
                None => format!("without uploaded maps the result is {working} px, the working resolution"),
            };
            return Err(SpecError::invalid(
                "spec.outputs.resolution",
                format!("{r} is out of range: use {MIN_OUTPUT} to {native} ({why})"),
            ));
        }
    };
    let resampled = map_sizes
        .iter()
        .filter(|(_, &(w, h))| w != output || h != output)
        .map(|(name, _)| name.clone())
        .collect();
    Ok(Sizes { output, resampled })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(list: &[(&str, u32, u32)]) -> BTreeMap<String, (u32, u32)> {
        list.iter()
            .map(|&(n, w, h)| (n.to_string(), (w, h)))
            .collect()
    }

    #[test]
    fn the_output_is_the_largest_map_up_to_the_limit() {
        let maps = sizes(&[("albedo", 2048, 2048), ("roughness", 1024, 1024)]);
        let s = output_sizes(&maps, None, 256, 2048).unwrap();
        assert_eq!(s.output, 2048);
        assert_eq!(s.resampled, vec!["roughness".to_string()]);
        let big = sizes(&[("albedo", 4096, 4096)]);
        assert_eq!(output_sizes(&big, None, 256, 2048).unwrap().output, 2048);
        assert_eq!(output_sizes(&big, None, 256, 4096).unwrap().output, 4096);
        let strip = sizes(&[("normal", 600, 300)]);
        let s = output_sizes(&strip, None, 256, 2048).unwrap();
        assert_eq!((s.output, s.resampled), (600, vec!["normal".to_string()]));
    }

    #[test]
    fn without_maps_the_output_is_the_working_resolution() {
        let s = output_sizes(&BTreeMap::new(), None, 256, 2048).unwrap();
        assert_eq!((s.output, s.resampled.len()), (256, 0));
    }

    #[test]
    fn a_spec_may_ask_for_a_smaller_size_only() {
        let maps = sizes(&[("albedo", 1024, 1024)]);
        assert_eq!(
            output_sizes(&maps, Some(512), 256, 2048).unwrap().output,
            512
        );
        assert_eq!(
            output_sizes(&maps, Some(1024), 256, 2048).unwrap().output,
            1024
        );
        for bad in [2048, 8, 0] {
            let e = output_sizes(&maps, Some(bad), 256, 2048).unwrap_err();
            assert_eq!(e.field, "spec.outputs.resolution");
            assert!(e.message.contains("16 to 1024"), "{}", e.message);
        }
        let e = output_sizes(&sizes(&[("albedo", 4096, 4096)]), Some(4096), 256, 2048).unwrap_err();
        assert!(
            e.message.contains("--max-output-resolution"),
            "{}",
            e.message
        );
    }
}
