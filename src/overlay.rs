//! Overlay video: what the core saw and concluded, for a person to look at a replay.
//!
//! A Y4M (4:2:0) stream at twice the model-input size: the model input in grey; the heatmap as
//! a red tint (faint below the threshold, solid above it); the measured centroid as a white
//! cross; the filtered leader position, projected back into the image, as a green square;
//! along the top, a bar coloured by track state (grey searching, green tracking, yellow
//! coasting, red lost, blue refused) with the state's name written on it.

use std::io::Write;

use crate::frame::to_luma8;
use crate::pipeline::StepRecord;
use crate::track::TrackState;

const SCALE: usize = 2;
const BAR: usize = 8;

/// Writes overlay frames.
pub struct OverlayWriter<W: Write> {
    enc: y4m::Encoder<W>,
    w: usize,
    h: usize,
    luma8: Vec<u8>,
    y: Vec<u8>,
    u: Vec<u8>,
    v: Vec<u8>,
}

// 3x5 glyphs, one row per u8 (bits 2..0 left to right).
fn glyph(c: u8) -> [u8; 5] {
    match c {
        b'A' => [0b010, 0b101, 0b111, 0b101, 0b101],
        b'C' => [0b011, 0b100, 0b100, 0b100, 0b011],
        b'D' => [0b110, 0b101, 0b101, 0b101, 0b110],
        b'E' => [0b111, 0b100, 0b110, 0b100, 0b111],
        b'F' => [0b111, 0b100, 0b110, 0b100, 0b100],
        b'G' => [0b011, 0b100, 0b101, 0b101, 0b011],
        b'H' => [0b101, 0b101, 0b111, 0b101, 0b101],
        b'I' => [0b111, 0b010, 0b010, 0b010, 0b111],
        b'K' => [0b101, 0b110, 0b100, 0b110, 0b101],
        b'L' => [0b100, 0b100, 0b100, 0b100, 0b111],
        b'N' => [0b101, 0b111, 0b111, 0b111, 0b101],
        b'O' => [0b010, 0b101, 0b101, 0b101, 0b010],
        b'R' => [0b110, 0b101, 0b110, 0b101, 0b101],
        b'S' => [0b011, 0b100, 0b010, 0b001, 0b110],
        b'T' => [0b111, 0b010, 0b010, 0b010, 0b010],
        b'U' => [0b101, 0b101, 0b101, 0b101, 0b111],
        _ => [0; 5],
    }
}

impl<W: Write> OverlayWriter<W> {
    /// `w x h` is the model-input size; `fps` the source's frame rate.
    pub fn new(out: W, w: usize, h: usize, fps: f64) -> Result<Self, y4m::Error> {
        let (ow, oh) = (w * SCALE, h * SCALE);
        let rate = y4m::Ratio::new((fps * 1000.0).round().max(1.0) as usize, 1000);
        let enc = y4m::encode(ow, oh, rate).with_colorspace(y4m::Colorspace::C420jpeg).write_header(out)?;
        Ok(Self { enc, w, h, luma8: vec![0; w * h], y: vec![0; ow * oh], u: vec![128; w * h], v: vec![128; w * h] })
    }

    /// Draws one frame from the model input, the heatmap and the record.
    pub fn write(
        &mut self,
        input: &[f32],
        heatmap: &[f32],
        threshold: f32,
        rec: &StepRecord,
        project: impl Fn(&nalgebra::Vector3<f64>) -> Option<[f64; 2]>,
    ) -> Result<(), y4m::Error> {
        let (w, h, ow) = (self.w, self.h, self.w * SCALE);
        to_luma8(input, &mut self.luma8);
        for j in 0..h * SCALE {
            for i in 0..ow {
                self.y[j * ow + i] = self.luma8[(j / SCALE) * w + i / SCALE];
            }
        }
        // Heatmap tint: chroma is one sample per model pixel at this scale.
        for ((u, v), &hv) in self.u.iter_mut().zip(self.v.iter_mut()).zip(&heatmap[..w * h]) {
            let p = if hv.is_finite() { hv.clamp(0.0, 1.0) } else { 1.0 };
            let (du, dv) = if p >= threshold { (-60.0, 110.0) } else { (-25.0 * p, 60.0 * p) };
            *u = (128.0 + du).round() as u8;
            *v = (128.0 + dv).round() as u8;
        }
        // Filtered position: green square.
        if let Some(c) = rec.leader_body_m.as_ref().and_then(&project) {
            self.square(c, 3, (44, 21));
        }
        if let Some([cx, cy]) = rec.blob.centroid_px.filter(|_| rec.refusal.is_none()) {
            self.cross(cx, cy);
        }
        // State bar.
        let (yv, uv, vv, name): (u8, u8, u8, &[u8]) = match (rec.refusal, rec.track) {
            (Some(_), _) => (60, 220, 110, b"REFUSED"),
            (None, TrackState::Searching) => (128, 128, 128, b"SEARCHING"),
            (None, TrackState::Confirming) => (128, 128, 128, b"CONFIRMING"),
            (None, TrackState::Tracking) => (150, 44, 21, b"TRACKING"),
            (None, TrackState::Coasting) => (210, 16, 146, b"COASTING"),
            (None, TrackState::Lost) => (81, 90, 240, b"LOST"),
        };
        for j in 0..BAR {
            self.y[j * ow..(j + 1) * ow].fill(yv);
        }
        for j in 0..BAR / SCALE {
            self.u[j * w..(j + 1) * w].fill(uv);
            self.v[j * w..(j + 1) * w].fill(vv);
        }
        let ink = if yv > 128 { 0 } else { 255 };
        for (n, &c) in name.iter().enumerate() {
            for (r, bits) in glyph(c).iter().enumerate() {
                for b in 0..3 {
                    if bits >> (2 - b) & 1 == 1 {
                        let (x, y) = (2 + n * 4 + b, 1 + r);
                        if x < ow {
                            self.y[y * ow + x] = ink;
                        }
                    }
                }
            }
        }
        self.enc.write_frame(&y4m::Frame::new([&self.y, &self.u, &self.v], None))
    }

    fn cross(&mut self, cx: f64, cy: f64) {
        let ow = self.w * SCALE;
        let oh = self.h * SCALE;
        let (x, y) = ((cx * SCALE as f64) as i64, (cy * SCALE as f64) as i64);
        for d in -5i64..=5 {
            for (px, py) in [(x + d, y), (x, y + d)] {
                if px >= 0 && py >= 0 && (px as usize) < ow && (py as usize) < oh {
                    self.y[py as usize * ow + px as usize] = 255;
                }
            }
        }
    }

    fn square(&mut self, c: [f64; 2], r: i64, (u, v): (u8, u8)) {
        let ow = self.w * SCALE;
        let oh = self.h * SCALE;
        let (x, y) = ((c[0] * SCALE as f64) as i64, (c[1] * SCALE as f64) as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                if dx.abs() != r && dy.abs() != r {
                    continue;
                }
                let (px, py) = (x + dx, y + dy);
                if px >= 0 && py >= 0 && (px as usize) < ow && (py as usize) < oh {
                    self.y[py as usize * ow + px as usize] = 200;
                    let k = (py as usize / SCALE) * self.w + px as usize / SCALE;
                    self.u[k] = u;
                    self.v[k] = v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_readable_y4m_at_twice_the_size() {
        let mut out = Vec::new();
        {
            let mut o = OverlayWriter::new(&mut out, 8, 12, 24.0).unwrap();
            let input = vec![0.5f32; 96];
            let mut heat = vec![0.0f32; 96];
            heat[8 * 8 + 4] = 1.0;
            let mut rec = StepRecord { track: TrackState::Tracking, ..Default::default() };
            rec.blob.centroid_px = Some([4.5, 8.5]);
            o.write(&input, &heat, 0.85, &rec, |_| None).unwrap();
            o.write(&input, &heat, 0.85, &StepRecord::default(), |_| None).unwrap();
        }
        let mut d = y4m::decode(std::io::Cursor::new(out)).unwrap();
        assert_eq!((d.get_width(), d.get_height()), (16, 24));
        let f = d.read_frame().unwrap();
        // The centroid cross is white at (9, 17) in the doubled image; grey elsewhere.
        assert_eq!(f.get_y_plane()[17 * 16 + 9], 255);
        assert_eq!(f.get_y_plane()[20 * 16 + 2], 128);
        // The thresholded pixel (4, 8) is tinted red, its neighbour is not.
        assert!(f.get_v_plane()[8 * 8 + 4] > 200);
        assert_eq!(f.get_v_plane()[8 * 8 + 5], 128);
        // The state bar is green (tracking): low V.
        assert!(f.get_v_plane()[0] < 60);
        assert!(d.read_frame().is_ok());
    }
}
