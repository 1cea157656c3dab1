//! Frames to files: an animated GIF (each frame quantised to its own 256-colour palette by NeuQuant, looping)
//! and PNG pictures. Both are written through a temporary file and renamed, so a failed write leaves
//! nothing at the path.

use std::io::BufWriter;
use std::path::Path;

use super::{Frame, RenderError};

fn io_err(p: &Path, e: std::io::Error) -> RenderError {
    RenderError::Write(format!("{}: {e}", p.display()))
}

/// The GIF frame delay for `fps` in GIF's unit (1/100 s), at least 2 (browsers slow shorter delays down).
pub fn delay_of(fps: f64) -> u16 {
    (100.0 / fps).round().clamp(2.0, 65535.0) as u16
}

/// Writes `frames` (all of one size) as a looping GIF at `fps` frames per second (rounded to GIF's 1/100 s).
pub fn write_gif(path: &Path, frames: &[Frame], fps: f64) -> Result<(), RenderError> {
    let Some(first) = frames.first() else {
        return Err(RenderError::Write(format!(
            "{}: no frames to write",
            path.display()
        )));
    };
    let (w, h) = (first.width, first.height);
    if w > u16::MAX as usize || h > u16::MAX as usize {
        return Err(RenderError::Size(format!(
            "a GIF frame of {w}x{h} is too large"
        )));
    }
    let delay = delay_of(fps);
    crate::atomic::write_file(
        path,
        |tmp| {
            let file = std::fs::File::create(tmp).map_err(|e| io_err(tmp, e))?;
            let gif_err =
                |e: gif::EncodingError| RenderError::Write(format!("{}: {e}", path.display()));
            let mut enc = gif::Encoder::new(BufWriter::new(file), w as u16, h as u16, &[])
                .map_err(gif_err)?;
            enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
            for f in frames {
                assert!(
                    f.width == w && f.height == h,
                    "GIF frames of different sizes"
                );
                let mut g = gif::Frame::from_rgb_speed(w as u16, h as u16, &f.rgb, 10);
                g.delay = delay;
                enc.write_frame(&g).map_err(gif_err)?;
            }
            let file = enc.into_inner().map_err(gif_err)?;
            file.into_inner()
                .map_err(|e| io_err(tmp, e.into_error()))?
                .sync_all()
                .map_err(|e| io_err(tmp, e))
        },
        io_err,
    )
}

/// Writes one frame as an RGB PNG.
pub fn write_png(path: &Path, frame: &Frame) -> Result<(), RenderError> {
    crate::atomic::write_file(
        path,
        |tmp| {
            let file = std::fs::File::create(tmp).map_err(|e| io_err(tmp, e))?;
            let png_err =
                |e: png::EncodingError| RenderError::Write(format!("{}: {e}", path.display()));
            let mut enc = png::Encoder::new(
                BufWriter::new(file),
                frame.width as u32,
                frame.height as u32,
            );
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(png_err)?;
            writer.write_image_data(&frame.rgb).map_err(png_err)?;
            writer.finish().map_err(png_err)
        },
        io_err,
    )
}

/// Reads an RGB or RGBA 8-bit PNG (the golden frames of the tests) as RGB.
pub fn read_png(path: &Path) -> Result<Frame, RenderError> {
    let bad = |e: String| RenderError::Write(format!("{}: {e}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .map_err(|e| bad(e.to_string()))?;
    let mut buf = vec![
        0u8;
        reader
            .output_buffer_size()
            .ok_or_else(|| bad("too large".into()))?
    ];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(bad("expected 8-bit channels".into()));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf[..w * h * 3].to_vec(),
        png::ColorType::Rgba => buf[..w * h * 4]
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        c => return Err(bad(format!("expected an RGB or RGBA picture, found {c:?}"))),
    };
    Ok(Frame {
        width: w,
        height: h,
        rgb,
    })
}
