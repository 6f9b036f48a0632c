//! The disk store's records, as prost messages (format `sqdm-learner-store/2`). prost encodes a
//! `double` as its 8 bytes, so every f64 comes back bit for bit; unknown fields are skipped, so a
//! later format can add fields without a migration.

use std::time::Duration;

use faer::Mat;
use prost::Message;

use super::ModelState;
use crate::gp::types::Hyperparameters;
use crate::proto;
use crate::session::ScanLine;

/// `sessions[id]`: the token and the filled-in config (the wire's `SessionConfig`).
#[derive(Clone, PartialEq, Message)]
pub(super) struct SessionRecord {
    #[prost(string, tag = "1")]
    pub token: String,
    #[prost(message, optional, tag = "2")]
    pub config: Option<proto::SessionConfig>,
}

/// `lines[(id, seq)]`: one committed line.
#[derive(Clone, PartialEq, Message)]
pub(super) struct LineRecord {
    #[prost(uint32, tag = "1")]
    pub index: u32,
    #[prost(uint64, tag = "2")]
    pub budget_nanos: u64,
    #[prost(double, repeated, tag = "3")]
    pub values: Vec<f64>,
    #[prost(bool, repeated, tag = "4")]
    pub valid: Vec<bool>,
}

/// A matrix, row-major.
#[derive(Clone, PartialEq, Message)]
pub(super) struct MatrixRecord {
    #[prost(uint32, tag = "1")]
    pub rows: u32,
    #[prost(uint32, tag = "2")]
    pub cols: u32,
    #[prost(double, repeated, tag = "3")]
    pub values: Vec<f64>,
}

/// `models[id]`: the latest hyperparameters, the model version they belong to, and how many
/// lines had been committed then (`line_seq`), so the load can bound the versions built since.
#[derive(Clone, PartialEq, Message)]
pub(super) struct ModelRecord {
    #[prost(uint64, tag = "1")]
    pub version: u64,
    #[prost(uint64, tag = "2")]
    pub line_seq: u64,
    #[prost(uint32, optional, tag = "3")]
    pub points_anchor: Option<u32>,
    #[prost(double, repeated, tag = "4")]
    pub log_ell: Vec<f64>,
    #[prost(double, tag = "5")]
    pub log_sf: f64,
    #[prost(double, tag = "6")]
    pub log_sn: f64,
    #[prost(double, tag = "7")]
    pub mean: f64,
    #[prost(message, optional, tag = "8")]
    pub points: Option<MatrixRecord>,
}

impl From<&ScanLine> for LineRecord {
    fn from(l: &ScanLine) -> Self {
        Self {
            index: l.index,
            budget_nanos: l.budget.as_nanos().min(u128::from(u64::MAX)) as u64,
            values: l.values.clone(),
            valid: l.valid.clone(),
        }
    }
}

impl From<LineRecord> for ScanLine {
    fn from(r: LineRecord) -> Self {
        Self {
            index: r.index,
            values: r.values,
            valid: r.valid,
            budget: Duration::from_nanos(r.budget_nanos),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        }
    }
}

impl ModelRecord {
    pub(super) fn new(h: &Hyperparameters, st: ModelState, line_seq: u64) -> Self {
        Self {
            version: st.version,
            line_seq,
            points_anchor: st.points_anchor,
            log_ell: h.log_ell.clone(),
            log_sf: h.log_sf,
            log_sn: h.log_sn,
            mean: h.mean,
            points: h.points.as_ref().map(|p| MatrixRecord {
                rows: p.nrows() as u32,
                cols: p.ncols() as u32,
                values: (0..p.nrows())
                    .flat_map(|i| (0..p.ncols()).map(move |j| p[(i, j)]))
                    .collect(),
            }),
        }
    }

    /// The hyperparameters and state; `None` if the point matrix's shape does not match its
    /// values (a damaged record).
    pub(super) fn into_model(self) -> Option<(Hyperparameters, ModelState, u64)> {
        let points = match self.points {
            None => None,
            Some(m) => {
                let (rows, cols) = (m.rows as usize, m.cols as usize);
                if rows.checked_mul(cols)? != m.values.len() {
                    return None;
                }
                Some(Mat::from_fn(rows, cols, |i, j| m.values[i * cols + j]))
            }
        };
        Some((
            Hyperparameters {
                log_ell: self.log_ell,
                log_sf: self.log_sf,
                log_sn: self.log_sn,
                mean: self.mean,
                points,
            },
            ModelState {
                version: self.version,
                points_anchor: self.points_anchor,
            },
            self.line_seq,
        ))
    }
}

/// Encodes a record.
pub(super) fn encode(m: &impl Message) -> Vec<u8> {
    m.encode_to_vec()
}
