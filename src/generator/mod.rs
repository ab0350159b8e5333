//! Stage two's second consumer of the shards: the SSDNeRF-style car generator (issue 24,
//! docs/generator.md). Triplane codes, one per training scene, decoded by one shared decoder
//! ([`crate::field::triplane_field`]), with a diffusion prior over the codes: the schedule,
//! v-prediction loss, DDIM and guidance step ([`diffusion`]), the denoising U-Net ([`unet`]) and
//! the moving average of its weights ([`ema`]), the guided step of reconstruction
//! ([`guidance`]). [`autodecode`] fits codes and decoder to baked scenes without the prior. Built in the order docs/generator.md gives.

pub mod autodecode;
pub mod codes;
pub mod conv;
pub mod diffusion;
pub mod ema;
pub mod guidance;
pub mod manifest;
pub mod reconstruct;
pub mod run;
pub mod sample;
pub mod unet;

use serde::{Deserialize, Serialize};

use crate::field::triplane::Triplane;

/// The generator's shapes as a manifest gives them (`manifests/generator/*.json`): the codes'
/// triplanes and the denoiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorModel {
    #[serde(default)]
    pub description: String,
    pub triplane: Triplane,
    pub unet: unet::UnetConfig,
    /// Where the prior diffuses (SSDNeRF's planes by default).
    #[serde(default)]
    pub prior_space: diffusion::PriorSpace,
}

impl GeneratorModel {
    /// Refuses shapes that do not fit together: the U-Net sees the triplane as 3·C channels of
    /// its side.
    pub fn validate(&self) -> Result<(), String> {
        self.unet.validate()?;
        self.prior_space.validate()?;
        if self.triplane.channels == 0 || self.triplane.resolution == 0 {
            return Err("the triplane needs channels and a resolution".into());
        }
        if self.unet.in_channels != self.triplane.n_features() || self.unet.side != self.triplane.resolution {
            return Err(format!(
                "the U-Net takes {} channels of side {}, the triplane is {} channels of side {}",
                self.unet.in_channels,
                self.unet.side,
                self.triplane.n_features(),
                self.triplane.resolution
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::tensor::Device;

    #[test]
    fn the_car_sets_splits_are_disjoint_and_follow_their_rule() {
        use crate::manifest::{resolve_file, CliOverrides};
        use std::collections::BTreeSet;
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/generator/bake");
        let plan = |n: &str| resolve_file(&dir.join(n), &CliOverrides::default()).unwrap();
        let (train, val, test) = (plan("train.json"), plan("val.json"), plan("test.json"));
        let names = |p: &crate::manifest::Plan| p.scenes.iter().map(|s| s.name.clone()).collect::<BTreeSet<_>>();
        let (a, b, c) = (names(&train), names(&val), names(&test));
        assert_eq!((a.len(), b.len(), c.len()), (74, 8, 10));
        assert!(a.is_disjoint(&b) && a.is_disjoint(&c) && b.is_disjoint(&c));
        // Procedural car i: validation if i mod 10 = 8, test if 9, training otherwise.
        for i in 0..80 {
            let name = format!("car_{i:03}");
            let want = match i % 10 {
                8 => &b,
                9 => &c,
                _ => &a,
            };
            assert!(want.contains(&name), "{name}");
        }
        assert!(c.contains("kenney-truck") && c.contains("kenney-van") && a.contains("kenney-sedan"));
        // One generated family for all three; 50 random training views, the 251-view spiral for
        // the others.
        let family = |p: &crate::manifest::Plan| p.generate.as_ref().map(|(_, g)| g.clone()).unwrap();
        assert_eq!(family(&train), family(&val));
        assert_eq!(family(&train), family(&test));
        assert_eq!(family(&train).family, crate::datagen::Family::Varied);
        assert!(train.scenes.iter().all(|s| s.poses.len() == 50));
        assert!(val.scenes.iter().chain(&test.scenes).all(|s| s.poses.len() == 251));
    }

    #[test]
    fn the_car_generators_manifest_loads_and_its_splits_are_disjoint() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/generator/cars.json");
        let m = manifest::GeneratorManifest::load(&path).unwrap();
        assert_eq!(m.model.unet, unet::UnetConfig::cars());
        let splits = m.resolve(&path).unwrap();
        assert_eq!(
            (splits.train.1.len(), splits.val.1.len(), splits.test.1.len()),
            (74, 8, 10)
        );
        // The long configuration loads and its shapes fit.
        let large = manifest::GeneratorManifest::load(&path.with_file_name("cars-large.json")).unwrap();
        assert_eq!(large.splits, m.splits);
        assert_eq!(large.training.inner_passes, vec![[0, 15], [2000, 3]]);
        // 74 codes of (3, 6, 32, 32) with their Adam moments fit in memory.
        assert_eq!(m.code_storage(74), codes::CodeStorage::Memory);
        assert_eq!(m.code_storage(100_000), codes::CodeStorage::Disk);
        // A manifest that shares a scene between splits is refused.
        let dir = tempfile::tempdir().unwrap();
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let bake = path.parent().unwrap().join("bake");
        v["splits"]["train"] = bake.join("train.json").display().to_string().into();
        v["splits"]["val"] = bake.join("val.json").display().to_string().into();
        v["splits"]["test"] = bake.join("train.json").display().to_string().into();
        let p = dir.path().join("bad.json");
        std::fs::write(&p, v.to_string()).unwrap();
        let bad = manifest::GeneratorManifest::load(&p).unwrap();
        let e = bad.resolve(&p).err().unwrap().to_string();
        assert!(e.contains("training and test splits share scene"), "{e}");
        // Shapes that do not fit are refused at load, naming the file.
        v["model"]["triplane"]["resolution"] = 16.into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(e.contains("bad.json") && e.contains("side 32"), "{e}");
        // U-Net steps of their own without a U-Net, or out of order, are refused.
        v["model"]["triplane"]["resolution"] = 32.into();
        v["training"]["prior_weight"] = 0.0.into();
        v["training"]["prior_passes"] = serde_json::json!([[0, 2]]);
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(
            e.contains("bad.json") && e.contains("prior_passes") && e.contains("prior_weight is 0"),
            "{e}"
        );
        v["training"]["prior_weight"] = 1.0.into();
        v["training"]["prior_passes"] = serde_json::json!([[5, 2], [5, 1]]);
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(
            e.contains("prior_passes: the iterations they start from must increase"),
            "{e}"
        );
        v["training"]["prior_passes"] = serde_json::json!([[0, 2]]);
        v["evaluation"]["guidance_scale"] = (-1.0).into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(
            e.contains("evaluation.guidance_scale must be finite and not negative"),
            "{e}"
        );
        v["evaluation"]["guidance_scale"] = serde_json::Value::Null;
        v["evaluation"]["guidance_rays"] = 0.into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(e.contains("evaluation.guidance_rays must be positive"), "{e}");
        v["evaluation"]["guidance_rays"] = serde_json::Value::Null;
        v["evaluation"]["draws"] = 0.into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = manifest::GeneratorManifest::load(&p).err().unwrap().to_string();
        assert!(e.contains("evaluation.draws must be at least 1"), "{e}");
    }

    #[test]
    fn the_papers_manifest_has_the_papers_parameter_counts() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/generator/paper.json");
        let m: GeneratorModel = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        m.validate().unwrap();
        assert_eq!(m.unet, unet::UnetConfig::paper());
        let device = Device::flex();
        assert_eq!(unet::Unet::new(m.unet.clone(), 0, &device).num_params(), 122_434_194);
        let decoder = crate::field::triplane_field::TriplaneDecoder::new(m.triplane, 0, &device);
        assert_eq!(decoder.num_params(), 2_564);
        // A triplane that the U-Net does not fit is refused.
        let wrong = GeneratorModel {
            triplane: Triplane {
                channels: 6,
                resolution: 64,
            },
            ..m
        };
        assert!(wrong.validate().unwrap_err().contains("side 128"));
    }
}
