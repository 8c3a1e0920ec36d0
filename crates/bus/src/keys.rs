//! Key expressions, all built from one site name so that several rigs (or several test runs)
//! can share a router without hearing each other.
//!
//! Layout: `gaslift/<site>/<part>/<topic>`, `<site>` defaulting to [`DEFAULT_SITE`].

use crate::error::BusError;

/// The site used when none is given (`--site`).
pub const DEFAULT_SITE: &str = "lab";

/// Every key expression of one site.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    site: String,
}

impl Keys {
    /// Keys for `site`. A site is one key chunk: non-empty, and none of `/ * $ ? #` (which are
    /// key-expression syntax in zenoh) nor whitespace.
    pub fn new(site: &str) -> Result<Self, BusError> {
        let bad = site.is_empty()
            || site
                .chars()
                .any(|c| matches!(c, '/' | '*' | '$' | '?' | '#') || c.is_whitespace());
        if bad {
            return Err(BusError::InvalidSite {
                site: site.to_string(),
            });
        }
        Ok(Self {
            site: site.to_string(),
        })
    }

    /// The site name.
    pub fn site(&self) -> &str {
        &self.site
    }

    /// `gaslift/<site>/<rest>`.
    pub fn key(&self, rest: &str) -> String {
        format!("gaslift/{}/{rest}", self.site)
    }

    /// `gaslift/<site>/**`: everything of this site (what the recorder subscribes to).
    pub fn all(&self) -> String {
        self.key("**")
    }
    /// Measurements, one [`crate::msg::Meas`] per sample.
    pub fn plant_meas(&self) -> String {
        self.key("plant/meas")
    }
    /// Commands to the plant, [`crate::msg::PlantCmd`].
    pub fn plant_cmd(&self) -> String {
        self.key("plant/cmd")
    }
    /// An operator's approval of a pending move, [`crate::msg::PlantApproval`].
    pub fn plant_approval(&self) -> String {
        self.key("plant/approval")
    }
    /// Plant status and command results, [`crate::msg::PlantStatus`].
    pub fn plant_status(&self) -> String {
        self.key("plant/status")
    }
    /// Twin predictions, one [`crate::msg::Pred`] per sample.
    pub fn twin_pred(&self) -> String {
        self.key("twin/pred")
    }
    /// Free-run forecasts, [`crate::msg::Forecast`].
    pub fn twin_forecast(&self) -> String {
        self.key("twin/forecast")
    }
    /// Cognitive tracker and node, [`crate::msg::Cognitive`].
    pub fn twin_cognitive(&self) -> String {
        self.key("twin/cognitive")
    }
    /// Retrain requests, [`crate::msg::RetrainRequest`].
    pub fn twin_retrain(&self) -> String {
        self.key("twin/retrain")
    }
    /// Posterior queryable: safetensors bytes -> [`crate::msg::PosteriorReply`]. A put on this
    /// key (safetensors bytes) announces the posterior now serving, so recordings hold it.
    pub fn twin_posterior(&self) -> String {
        self.key("twin/posterior")
    }
    /// The online-learning service's status, [`crate::msg::TrainerStatus`].
    pub fn trainer_status(&self) -> String {
        self.key("trainer/status")
    }
    /// Gas-allocation decisions of the optimiser, [`crate::msg::Decision`].
    pub fn twin_decision(&self) -> String {
        self.key("twin/decision")
    }
    /// Twin status, [`crate::msg::TwinStatus`].
    pub fn twin_status(&self) -> String {
        self.key("twin/status")
    }

    /// The topic part of a key of this site (`plant/meas` for `gaslift/lab/plant/meas`), or
    /// `None` for a key of another site or prefix.
    pub fn topic_of<'a>(&self, key: &'a str) -> Option<&'a str> {
        key.strip_prefix("gaslift/")?
            .strip_prefix(self.site.as_str())?
            .strip_prefix('/')
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_built_from_the_site() {
        let k = Keys::new("rig2").unwrap();
        assert_eq!(k.plant_meas(), "gaslift/rig2/plant/meas");
        assert_eq!(k.twin_posterior(), "gaslift/rig2/twin/posterior");
        assert_eq!(k.all(), "gaslift/rig2/**");
        assert_eq!(k.topic_of("gaslift/rig2/twin/pred"), Some("twin/pred"));
        assert_eq!(k.topic_of("gaslift/lab/twin/pred"), None);
        assert_eq!(k.topic_of("gaslift/rig22/twin/pred"), None);
    }

    #[test]
    fn bad_sites_are_rejected() {
        for s in ["", "a/b", "a*", "$x", "a b"] {
            let e = Keys::new(s).unwrap_err();
            assert!(e.to_string().contains("site"), "{e}");
        }
    }
}
