//! Animated images of a sequence of renderings: APNG (through the `png` crate) and animated WebP
//! (lossless VP8L frames from `image-webp`, put into the RIFF animation container here, since
//! that crate writes still images only).

use ndarray::Array4;

use super::error::MaterialError;

/// `[1, 3, H, W]` in [0, 1] as interleaved 8-bit RGB, with its width and height.
fn rgb8(img: &Array4<f32>) -> Result<(Vec<u8>, u32, u32), MaterialError> {
    let (n, c, h, w) = img.dim();
    if n != 1 || c != 3 || h == 0 || w == 0 {
        return Err(MaterialError::encode(
            "an animation frame",
            format!("expected a [1, 3, H, W] image, got {:?}", img.shape()),
        ));
    }
    let mut out = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            for ch in 0..3 {
                out.push((img[[0, ch, y, x]].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    Ok((out, w as u32, h as u32))
}

/// Every frame must have the first one's size.
fn frames_rgb8(frames: &[Array4<f32>]) -> Result<(Vec<Vec<u8>>, u32, u32), MaterialError> {
    let what = "the animation";
    let first = frames
        .first()
        .ok_or_else(|| MaterialError::encode(what, "no frames"))?;
    let (_, w, h) = rgb8(first)?;
    let mut out = Vec::with_capacity(frames.len());
    for f in frames {
        let (data, fw, fh) = rgb8(f)?;
        if (fw, fh) != (w, h) {
            return Err(MaterialError::encode(what, "frames differ in size"));
        }
        out.push(data);
    }
    Ok((out, w, h))
}

/// An APNG that loops forever, each frame shown `delay_ms` milliseconds. Readers without APNG
/// support show the first frame.
pub fn encode_apng(frames: &[Array4<f32>], delay_ms: u16) -> Result<Vec<u8>, MaterialError> {
    let (data, w, h) = frames_rgb8(frames)?;
    let err = |e: png::EncodingError| MaterialError::encode("the animation (APNG)", e);
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_animated(data.len() as u32, 0).map_err(err)?;
        enc.set_frame_delay(delay_ms, 1000).map_err(err)?;
        let mut writer = enc.write_header().map_err(err)?;
        for frame in &data {
            writer.write_image_data(frame).map_err(err)?;
        }
        writer.finish().map_err(err)?;
    }
    Ok(out)
}

/// The `VP8L` chunk (header, payload and padding) of a still WebP file.
fn vp8l_chunk(still: &[u8]) -> Option<&[u8]> {
    let mut at = 12; // "RIFF" size "WEBP"
    while at + 8 <= still.len() {
        let size = u32::from_le_bytes(still[at + 4..at + 8].try_into().ok()?) as usize;
        let end = at + 8 + size + (size & 1);
        if &still[at..at + 4] == b"VP8L" {
            return still.get(at..end.min(still.len()));
        }
        at = end;
    }
    None
}

fn put_u24(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes()[..3]);
}

fn chunk(out: &mut Vec<u8>, fourcc: &[u8; 4], payload: &[u8]) {
    out.extend_from_slice(fourcc);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
    if payload.len() % 2 == 1 {
        out.push(0);
    }
}

/// A lossless animated WebP that loops forever, each frame shown `delay_ms` milliseconds.
pub fn encode_webp_animation(
    frames: &[Array4<f32>],
    delay_ms: u16,
) -> Result<Vec<u8>, MaterialError> {
    let (data, w, h) = frames_rgb8(frames)?;
    let what = "the animation (WebP)";
    // The container stores sizes minus one in 24 bits.
    if w > 1 << 14 || h > 1 << 14 {
        return Err(MaterialError::encode(what, "frames larger than 16384 px"));
    }
    let mut body = Vec::new();
    let mut vp8x = vec![0x02, 0, 0, 0]; // flags: animation
    put_u24(&mut vp8x, w - 1);
    put_u24(&mut vp8x, h - 1);
    chunk(&mut body, b"VP8X", &vp8x);
    // Background colour (BGRA, white) and loop count 0 (forever).
    chunk(&mut body, b"ANIM", &[255, 255, 255, 255, 0, 0]);
    for frame in &data {
        let mut still = Vec::new();
        image_webp::WebPEncoder::new(&mut still)
            .encode(frame, w, h, image_webp::ColorType::Rgb8)
            .map_err(|e| MaterialError::encode(what, e))?;
        let vp8l = vp8l_chunk(&still)
            .ok_or_else(|| MaterialError::encode(what, "the encoder wrote no VP8L chunk"))?;
        let mut anmf = Vec::with_capacity(16 + vp8l.len());
        put_u24(&mut anmf, 0); // x / 2
        put_u24(&mut anmf, 0); // y / 2
        put_u24(&mut anmf, w - 1);
        put_u24(&mut anmf, h - 1);
        put_u24(&mut anmf, delay_ms as u32);
        anmf.push(0x02); // do not blend (frames are opaque), no disposal
        anmf.extend_from_slice(vp8l);
        chunk(&mut body, b"ANMF", &anmf);
    }
    let mut out = Vec::with_capacity(body.len() + 12);
    out.extend_from_slice(b"RIFF");
    out.extend_from_slice(&(body.len() as u32 + 4).to_le_bytes());
    out.extend_from_slice(b"WEBP");
    out.extend_from_slice(&body);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three frames of a gradient whose brightness changes frame to frame.
    fn frames() -> Vec<Array4<f32>> {
        (0..3)
            .map(|i| {
                Array4::from_shape_fn((1, 3, 5, 7), |(_, c, y, x)| {
                    (x as f32 / 7.0 + y as f32 / 10.0 + c as f32 * 0.1 + i as f32 * 0.2) % 1.0
                })
            })
            .collect()
    }

    #[test]
    fn apng_holds_every_frame() {
        let src = frames();
        let bytes = encode_apng(&src, 125).unwrap();
        let mut dec = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let info = dec.info();
        assert_eq!((info.width, info.height), (7, 5));
        let actl = info.animation_control.unwrap();
        assert_eq!((actl.num_frames, actl.num_plays), (3, 0));
        let mut buf = vec![0; dec.output_buffer_size().unwrap()];
        for f in &src {
            dec.next_frame(&mut buf).unwrap();
            let fctl = dec.info().frame_control.unwrap();
            assert_eq!((fctl.delay_num, fctl.delay_den), (125, 1000));
            assert_eq!(buf, rgb8(f).unwrap().0);
        }
    }

    #[test]
    fn webp_holds_every_frame() {
        let src = frames();
        let bytes = encode_webp_animation(&src, 125).unwrap();
        let mut dec = image_webp::WebPDecoder::new(std::io::Cursor::new(bytes)).unwrap();
        assert!(dec.is_animated());
        assert_eq!(dec.num_frames(), 3);
        assert_eq!(dec.dimensions(), (7, 5));
        let mut buf = vec![0; dec.output_buffer_size().unwrap()];
        for f in &src {
            assert_eq!(dec.read_frame(&mut buf).unwrap(), 125);
            assert!(!dec.has_alpha(), "opaque frames decode as RGB");
            assert_eq!(buf, rgb8(f).unwrap().0);
        }
    }

    #[test]
    fn frames_of_different_sizes_are_refused() {
        let mut src = frames();
        src.push(Array4::zeros((1, 3, 2, 2)));
        assert!(encode_apng(&src, 100).is_err());
        assert!(encode_webp_animation(&[], 100).is_err());
    }
}
