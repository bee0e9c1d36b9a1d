//! A structural check of JPEG data before it is decoded: decoders fill what
//! a truncated or inconsistent file lacks with grey and report success, so
//! a cut file would silently give other hidden states. The check walks the
//! markers from start-of-image to end-of-image (every segment whole, the
//! entropy-coded data of every scan up to its closing marker) and bounds the
//! frame header's size by the scan data: every 8 x 8 block's DC coefficient
//! is Huffman-coded with at least one bit, so a frame of `W x H` needs at
//! least `ceil(W/8) ceil(H/8) / 4` bits of scan data (the `/ 4` leaves room
//! for chroma-first sampling layouts). Trailing bytes after end-of-image are
//! allowed, as decoders allow them.

/// Why `b` is not a whole JPEG stream, in words; `Ok` when it is.
pub fn check(b: &[u8]) -> Result<(), String> {
    const TRUNCATED: &str = "ends before its end-of-image marker (a truncated JPEG)";
    if b.len() < 4 || b[..2] != [0xFF, 0xD8] {
        return Err("no JPEG start-of-image marker".into());
    }
    let mut i = 2;
    let mut frame = None;
    let mut scan_bytes = 0usize;
    loop {
        if i >= b.len() {
            return Err(TRUNCATED.into());
        }
        if b[i] != 0xFF {
            return Err(format!("no JPEG marker at byte {i}"));
        }
        while i < b.len() && b[i] == 0xFF {
            i += 1;
        }
        let Some(&m) = b.get(i) else {
            return Err(TRUNCATED.into());
        };
        i += 1;
        match m {
            0xD9 => break,
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let len = match b.get(i..i + 2) {
            Some(l) => u16::from_be_bytes([l[0], l[1]]) as usize,
            None => return Err(TRUNCATED.into()),
        };
        if len < 2 {
            return Err(format!("a segment length of {len} at byte {i}"));
        }
        let Some(seg) = b.get(i + 2..i + len) else {
            return Err(TRUNCATED.into());
        };
        let sof = matches!(m, 0xC0..=0xCF) && !matches!(m, 0xC4 | 0xC8 | 0xCC);
        if sof && seg.len() >= 5 {
            let h = u16::from_be_bytes([seg[1], seg[2]]) as usize;
            let w = u16::from_be_bytes([seg[3], seg[4]]) as usize;
            frame = Some((w, h));
        }
        i += len;
        if m == 0xDA {
            let start = i;
            loop {
                match (b.get(i), b.get(i + 1)) {
                    (Some(0xFF), Some(&n)) if n != 0x00 && !(0xD0..=0xD7).contains(&n) => break,
                    (Some(_), Some(_)) => i += 1,
                    _ => return Err(TRUNCATED.into()),
                }
            }
            scan_bytes += i - start;
        }
    }
    let Some((w, h)) = frame else {
        return Err("no frame header (SOF marker)".into());
    };
    let min_bits = w.div_ceil(8) * h.div_ceil(8) / 4;
    if scan_bytes * 8 < min_bits {
        return Err(format!(
            "its frame header says {w} x {h}, but its scan data ({scan_bytes} bytes) is too \
             short for an image of that size"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded `w x h` JPEG from the `image` crate's encoder.
    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let mut rng = ewam_kernels::rng::SplitMix64::new(u64::from(w * 31 + h));
        let data: Vec<u8> = (0..w * h * 3)
            .map(|_| (rng.next_u64() >> 56) as u8)
            .collect();
        let img = image::RgbImage::from_raw(w, h, data).unwrap();
        let mut out = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        out
    }

    #[test]
    fn whole_jpegs_pass_and_cut_or_inflated_ones_are_named() {
        for (w, h) in [(64, 64), (33, 17), (1, 1), (200, 120)] {
            let b = jpeg(w, h);
            check(&b).unwrap();
            let mut trailing = b.clone();
            trailing.extend_from_slice(b"\0\0trailer");
            check(&trailing).unwrap();
            for cut in [b.len() / 2, b.len() / 5, b.len() - 2] {
                let e = check(&b[..cut]).unwrap_err();
                assert!(e.contains("truncated"), "{w}x{h} cut at {cut}: {e}");
            }
            // Just after the start-of-scan header.
            let sos = b.windows(2).position(|p| p == [0xFF, 0xDA]).unwrap();
            let sos_len = u16::from_be_bytes([b[sos + 2], b[sos + 3]]) as usize;
            let e = check(&b[..sos + 2 + sos_len + 1]).unwrap_err();
            assert!(e.contains("truncated"), "{e}");
        }
        // The frame header of a 64 x 64 JPEG claiming 4096 x 4096.
        let mut b = jpeg(64, 64);
        let sof = b.windows(2).position(|p| p == [0xFF, 0xC0]).unwrap();
        b[sof + 5..sof + 9].copy_from_slice(&[0x10, 0x00, 0x10, 0x00]);
        let e = check(&b).unwrap_err();
        assert!(e.contains("4096 x 4096") && e.contains("too short"), "{e}");
        assert!(check(b"\x89PNG").unwrap_err().contains("start-of-image"));
    }
}
