//! The first disk format (`sqdm-learner-store/1`): records in a small fixed little-endian
//! encoding, decoded here only to migrate a file to the prost records of [`super::record`] when
//! it is opened. Decoders return `None` on any malformation, never panic.

use std::time::Duration;

use faer::Mat;

use super::ModelState;
use crate::gp::types::Hyperparameters;
use crate::session::ScanLine;

/// The format tag of the files this module reads.
pub(super) const FORMAT_V1: &str = "sqdm-learner-store/1";

pub(super) struct Reader<'a>(pub(super) &'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.0.len() < n {
            return None;
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Some(a)
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn f64(&mut self) -> Option<f64> {
        Some(f64::from_bits(self.u64()?))
    }
    pub(super) fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    /// A count of items of `size` bytes each, checked against what is left (no huge allocation
    /// from a damaged length).
    fn count(&mut self, size: usize) -> Option<usize> {
        let n = self.u32()? as usize;
        (n.checked_mul(size)? <= self.0.len()).then_some(n)
    }
}

/// A v1 `sessions` value: the length-prefixed token, then the prost-encoded config.
pub(super) fn decode_session(b: &[u8]) -> Option<(String, &[u8])> {
    let mut r = Reader(b);
    let token = String::from_utf8(r.bytes()?.to_vec()).ok()?;
    Some((token, r.0))
}

pub(super) fn decode_line(b: &[u8]) -> Option<ScanLine> {
    let mut r = Reader(b);
    let index = r.u32()?;
    let budget = Duration::from_nanos(r.u64()?);
    let n = r.count(8)?;
    let values = (0..n).map(|_| r.f64()).collect::<Option<Vec<_>>>()?;
    let m = r.count(1)?;
    let valid = r.take(m)?.iter().map(|&b| b != 0).collect();
    r.0.is_empty().then_some(ScanLine {
        index,
        values,
        valid,
        budget,
        feedforward: Vec::new(),
        pixel_dwell_s: None,
    })
}

pub(super) fn decode_model(b: &[u8]) -> Option<(Hyperparameters, ModelState, u64)> {
    let mut r = Reader(b);
    let version = r.u64()?;
    let seq = r.u64()?;
    let anchor = r.u64()?;
    let points_anchor = if anchor == u64::MAX {
        None
    } else {
        Some(u32::try_from(anchor).ok()?)
    };
    let n = r.count(8)?;
    let log_ell = (0..n).map(|_| r.f64()).collect::<Option<Vec<_>>>()?;
    let log_sf = r.f64()?;
    let log_sn = r.f64()?;
    let mean = r.f64()?;
    let rows = r.u32()?;
    let points = if rows == u32::MAX {
        None
    } else {
        let rows = rows as usize;
        let cols = r.u32()? as usize;
        if rows.checked_mul(cols)?.checked_mul(8)? != r.0.len() {
            return None;
        }
        let vals = (0..rows * cols)
            .map(|_| r.f64())
            .collect::<Option<Vec<_>>>()?;
        Some(Mat::from_fn(rows, cols, |i, j| vals[i * cols + j]))
    };
    r.0.is_empty().then_some((
        Hyperparameters {
            log_ell,
            log_sf,
            log_sn,
            mean,
            points,
        },
        ModelState {
            version,
            points_anchor,
        },
        seq,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn damaged_v1_records_are_none_not_panics() {
        assert!(decode_line(&[1, 2, 3]).is_none());
        // index 2, budget 1 s, one value 1.0, one valid flag.
        let mut b = Vec::new();
        b.extend(2u32.to_le_bytes());
        b.extend(1_000_000_000u64.to_le_bytes());
        b.extend(1u32.to_le_bytes());
        b.extend(1.0f64.to_bits().to_le_bytes());
        b.extend(1u32.to_le_bytes());
        b.push(1);
        assert_eq!(
            decode_line(&b),
            Some(ScanLine {
                index: 2,
                values: vec![1.0],
                valid: vec![true],
                budget: Duration::from_secs(1),
                feedforward: Vec::new(),
                pixel_dwell_s: None,
            })
        );
        b[12] = 0xff; // the value count
        assert!(decode_line(&b).is_none());
        assert!(decode_model(&[0; 30]).is_none());
        assert!(decode_session(&[9, 0, 0, 0, b'a']).is_none());
    }
}
