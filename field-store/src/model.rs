//! The file side of field models: reading the distance volume a
//! command is given, and the `x,y,z` / `x,y,z,d,gx,gy,gz` point files of `query`.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::Context;
use neural_field::{DistanceField, SdfVolume};

/// Reads a distance volume written by `field-store sdf`.
pub fn read_sdf(path: &Path) -> anyhow::Result<SdfVolume> {
    SdfVolume::read_nifti_mm(path).with_context(|| format!("cannot use {} as a distance volume", path.display()))
}

/// Reads `x,y,z` rows (metres, patient frame); a first line that is not numbers is a
/// header; blank lines and `#` comments are skipped.
pub fn read_points(reader: impl BufRead, name: &str) -> anyhow::Result<Vec<[f64; 3]>> {
    let mut points = Vec::new();
    for (n, line) in reader.lines().enumerate() {
        let line = line.with_context(|| format!("cannot read {name}"))?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        match parsed {
            Ok(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => points.push([v[0], v[1], v[2]]),
            Ok(v) if v.len() == 3 => anyhow::bail!("{name} line {}: coordinates must be finite", n + 1),
            Ok(v) => anyhow::bail!("{name} line {}: expected 3 numbers x,y,z, found {}", n + 1, v.len()),
            Err(_) if points.is_empty() && n == 0 => continue,
            Err(e) => anyhow::bail!("{name} line {}: {e}: {line:?}", n + 1),
        }
    }
    Ok(points)
}

/// Answers `points` with `field` and writes `x,y,z,d,gx,gy,gz` rows with a header.
pub fn write_answers(field: &dyn DistanceField, points: &[[f64; 3]], mut out: impl Write) -> anyhow::Result<()> {
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    field.query(points, &mut d, &mut g)?;
    writeln!(out, "x,y,z,d,gx,gy,gz")?;
    for ((p, d), g) in points.iter().zip(&d).zip(&g) {
        writeln!(out, "{},{},{},{},{},{},{}", p[0], p[1], p[2], d, g[0], g[1], g[2])?;
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_files_take_a_header_and_comments_and_name_bad_lines() {
        let text = "x,y,z\n# a comment\n0.1, 0.2,0.3\n\n-1e-3,0,2\n";
        assert_eq!(read_points(text.as_bytes(), "p.csv").unwrap(), vec![[0.1, 0.2, 0.3], [-1e-3, 0.0, 2.0]]);
        let err = read_points("0,0,0\n1,2\n".as_bytes(), "p.csv").unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("found 2"), "{err}");
        let err = read_points("0,0,0\n1,x,2\n".as_bytes(), "p.csv").unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
        assert!(read_points("nan,0,0\n".as_bytes(), "p.csv").is_err());
    }
}
