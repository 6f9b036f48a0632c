//! Test surfaces: built from electrostatics ([`electrostatics`]) or read from map files
//! ([`file`]), as a [`Surface`]: the dip centres and the reference image per pixel on a
//! [`Grid`].

mod electrostatics;
pub mod file;
mod maps;
mod model;

pub use maps::{BadMap, MapFile, MapKind, SurfaceFileError};
pub use model::{
    Grid, Surface, SurfaceConfig, SurfaceError, SurfaceKind, max_line_step, max_neighbour_step,
};

use crate::plant::PlantConfig;

impl Surface {
    /// Builds the surface `cfg` describes with the spectrum of `plant`: from its map files
    /// when it names any, else from electrostatics.
    pub fn build(cfg: &SurfaceConfig, plant: &PlantConfig) -> Result<Self, SurfaceError> {
        if cfg.maps.is_empty() {
            electrostatics::build(cfg, plant)
        } else {
            Ok(file::load(cfg, plant)?)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_surface_is_scaled_and_dips_differ() {
        let plant = PlantConfig::default();
        let cfg = SurfaceConfig {
            kind: SurfaceKind::Random,
            seed: 3,
            ..Default::default()
        };
        let s = Surface::build(&cfg, &plant).unwrap();
        let step = (max_neighbour_step(&s.centre_minus, 24, 24)).max(max_neighbour_step(
            &s.centre_plus,
            24,
            24,
        ));
        assert!((step / plant.dip_width_v - 2.0).abs() < 1e-6, "{step}");
        // The topography term moves V- and V+ apart: their deviations are not the same map.
        let dm: Vec<f64> = s
            .reference_minus
            .iter()
            .map(|v| v - s.reference_minus[0])
            .collect();
        let dp: Vec<f64> = s
            .reference_plus
            .iter()
            .map(|v| v - s.reference_plus[0])
            .collect();
        let diff = dm
            .iter()
            .zip(&dp)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff > 1e-3, "{diff}");
        let again = Surface::build(&cfg, &plant).unwrap();
        assert_eq!(s.reference_plus, again.reference_plus);
    }
}
