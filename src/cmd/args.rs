//! Argument parsers that range-check what they parse: a number that is not
//! finite, out of range or overflowing is a usage error (exit 64), never a
//! silent clamp or a run that does nothing.

/// Seconds: finite, in (0, 10⁶].
pub fn seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("not a number: {e}"))?;
    if v.is_finite() && v > 0.0 && v <= 1e6 {
        Ok(v)
    } else {
        Err(format!("{v} s is not in (0, 1e6]"))
    }
}

/// A pixel distance: finite, in [0, 50].
pub fn pixels(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("not a number: {e}"))?;
    if v.is_finite() && (0.0..=50.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} px is not in [0, 50]"))
    }
}

/// A person's box `x,y,w,h` in pixels: four finite numbers, w and h > 0.
#[cfg_attr(not(feature = "onnx"), allow(dead_code))]
pub fn pixel_box(s: &str) -> Result<[f64; 4], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, w, h] = parts[..] else {
        return Err(format!("{s:?}: expected x,y,w,h (four numbers)"));
    };
    let mut b = [0.0f64; 4];
    for (o, p) in b.iter_mut().zip([x, y, w, h]) {
        *o = p.parse().map_err(|e| format!("{p:?} in {s:?}: {e}"))?;
        if !o.is_finite() || o.abs() > 1e5 {
            return Err(format!("{p:?} in {s:?} is not a pixel coordinate"));
        }
    }
    if b[2] <= 0.0 || b[3] <= 0.0 {
        return Err(format!("{s:?}: width and height must be > 0"));
    }
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_range_checked() {
        assert_eq!(seconds("2.5"), Ok(2.5));
        for bad in ["NaN", "inf", "0", "-1", "1e7", "x"] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(pixels("1.5"), Ok(1.5));
        assert!(pixels("NaN").is_err() && pixels("51").is_err());
        assert_eq!(pixel_box("10,20,30,40"), Ok([10.0, 20.0, 30.0, 40.0]));
        assert_eq!(pixel_box(" 1, 2 ,3,4"), Ok([1.0, 2.0, 3.0, 4.0]));
        for bad in [
            "1,2,3",
            "1,2,3,4,5",
            "NaN,2,3,4",
            "1,2,0,4",
            "1,2,3,-4",
            "a,b,c,d",
        ] {
            assert!(pixel_box(bad).is_err(), "{bad}");
        }
    }
}
