//! Just enough of NumPy's `.npy` format (versions 1–3, little-endian float32 / float64, C order) to read ExORL's
//! episode files, and to write them in tests and tools.

use std::io::Write;

/// A decoded array: its shape and its values widened to `f64` or kept as `f32`.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl NpyArray {
    pub fn dtype(&self) -> &'static str {
        match self.data {
            NpyData::F32(_) => "float32",
            NpyData::F64(_) => "float64",
        }
    }
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// Parses one `.npy` file's bytes. Errors are short phrases for the caller to prefix with the file name.
pub fn parse(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not a .npy array (bad magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "non-UTF-8 .npy header")?;
    let field = |key: &str| -> Result<&str, String> {
        let at = header
            .find(&format!("'{key}'"))
            .ok_or(format!("no '{key}' in .npy header"))?;
        let rest = header[at + key.len() + 2..].trim_start();
        Ok(rest
            .strip_prefix(':')
            .ok_or("malformed .npy header")?
            .trim_start())
    };
    let descr = field("descr")?;
    let descr = descr.get(1..4).ok_or("malformed descr")?;
    if field("fortran_order")?.starts_with("True") {
        return Err("Fortran-ordered arrays are not supported".into());
    }
    let shape_s = field("shape")?;
    let close = shape_s.find(')').ok_or("malformed shape")?;
    let shape: Vec<usize> = shape_s[1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry '{s}'"))
        })
        .collect::<Result<_, _>>()?;
    let count: usize = shape.iter().product();
    let body = &bytes[start + header_len..];
    let data = match descr {
        "<f4" => {
            let need = count * 4;
            if body.len() != need {
                return Err(format!(
                    "data holds {} bytes, the shape {shape:?} needs {need}: truncated or corrupt",
                    body.len()
                ));
            }
            NpyData::F32(
                body.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            )
        }
        "<f8" => {
            let need = count * 8;
            if body.len() != need {
                return Err(format!(
                    "data holds {} bytes, the shape {shape:?} needs {need}: truncated or corrupt",
                    body.len()
                ));
            }
            NpyData::F64(
                body.chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            )
        }
        other => {
            return Err(format!(
                "unsupported dtype '{other}' (expected little-endian float32 or float64)"
            ));
        }
    };
    Ok(NpyArray { shape, data })
}

/// Encodes an array as a version-1 `.npy` file.
pub fn encode(a: &NpyArray) -> Vec<u8> {
    let descr = match a.data {
        NpyData::F32(_) => "<f4",
        NpyData::F64(_) => "<f8",
    };
    let shape = match a.shape.len() {
        1 => format!("({},)", a.shape[0]),
        _ => format!(
            "({})",
            a.shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    // pad so that the data starts at a multiple of 64 bytes, ending in a newline
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len());
    out.write_all(MAGIC).unwrap();
    out.write_all(&[1, 0]).unwrap();
    out.write_all(&(header.len() as u16).to_le_bytes()).unwrap();
    out.write_all(header.as_bytes()).unwrap();
    match &a.data {
        NpyData::F32(v) => v
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        NpyData::F64(v) => v
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let a = NpyArray {
            shape: vec![3, 2],
            data: NpyData::F32(vec![1.0, -2.5, 3.0, 0.0, f32::MAX, 7.0]),
        };
        let bytes = encode(&a);
        assert_eq!(
            (10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize) % 64,
            0
        );
        assert_eq!(parse(&bytes).unwrap(), a);
        let b = NpyArray {
            shape: vec![4],
            data: NpyData::F64(vec![1.0, 2.0, 3.0, 4.5]),
        };
        assert_eq!(parse(&encode(&b)).unwrap(), b);
        assert!(
            parse(&bytes[..bytes.len() - 3])
                .unwrap_err()
                .contains("truncated")
        );
        assert!(parse(b"PK\x03\x04garbage").unwrap_err().contains("magic"));
        // a header written by numpy itself (version 1.0, shape (2, 3), float64)
        let mut np =
            b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }"
                .to_vec();
        np.resize(10 + 0x76 - 1, b' ');
        np.push(b'\n');
        for i in 0..6 {
            np.extend_from_slice(&(i as f64).to_le_bytes());
        }
        let p = parse(&np).unwrap();
        assert_eq!(p.shape, vec![2, 3]);
        assert_eq!(p.data, NpyData::F64((0..6).map(|i| i as f64).collect()));
    }
}
