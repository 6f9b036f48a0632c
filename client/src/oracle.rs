//! The physical limit of line-wise feedforward: `V_FF(., y+1)` is the true next line.
//!
//! No real instrument has it; it tells how fast a scan could be with this ESC and noise if the
//! feedforward were perfect, so every other source can be reported against it.

use crate::feedforward::{Feedforward, FeedforwardError, FfKind, Prediction};
use crate::plant::Dip;
use crate::surface::{Grid, Surface};

/// Feeds forward the reference (true) values of the next line.
#[derive(Debug, Clone)]
pub struct Oracle {
    reference: Vec<f64>,
    width: usize,
}

impl Oracle {
    /// The oracle of `dip` on `surface`.
    pub fn new(surface: &Surface, dip: Dip) -> Self {
        Self {
            reference: surface.reference(dip).to_vec(),
            width: surface.grid.width,
        }
    }
}

impl Feedforward for Oracle {
    fn name(&self) -> String {
        "oracle".into()
    }

    fn start(&mut self, grid: &Grid, _dip: Dip, _backward_s: f64) -> Result<(), FeedforwardError> {
        if grid.width != self.width || grid.width * grid.height != self.reference.len() {
            return Err(FeedforwardError::Config(format!(
                "oracle built for {} pixels of width {}, scan grid is {} x {}",
                self.reference.len(),
                self.width,
                grid.width,
                grid.height
            )));
        }
        Ok(())
    }

    fn predict_next(
        &mut self,
        measured: &[Vec<f64>],
        _: f64,
    ) -> Result<Prediction, FeedforwardError> {
        let k0 = measured.len() * self.width;
        Ok(Prediction {
            values: self.reference.get(k0..k0 + self.width).map(<[f64]>::to_vec),
            kind: Some(FfKind::Oracle),
            learner: None,
            std: None,
            dwell: None,
        })
    }
}
