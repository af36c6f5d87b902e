//! The clutch a connection asks for in its query string.

use std::collections::HashMap;

use crate::engine::{ClutchMode, ClutchOptions, Selector};

/// The clutch a connection asked for in its query string (`?mode=auto&percentile=80`),
/// parsed but not yet validated: the engine's [`Clutch::new`] does that, naming the query
/// keys ([`OpenpiNames`]). Without `mode` the server's default clutch applies.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConnClutch {
    pub options: ClutchOptions,
    pub seed: Option<u64>,
}

impl ConnClutch {
    /// Parses `mode`, `threshold`, `percentile`, `num_candidates`, `num_steps`,
    /// `selector`, `symmetric` and `seed` from a query string's pairs; unknown keys are an
    /// error (a typo would otherwise silently run the default).
    pub fn from_query(query: &HashMap<String, String>) -> Result<Self, String> {
        let mut c = ConnClutch::default();
        let o = &mut c.options;
        for (k, v) in query {
            let bad = |rule: &str| format!("query {k}={v}: {rule}");
            let number = || v.parse::<f32>().map_err(|_| bad("must be a number"));
            let integer = || v.parse::<usize>().map_err(|_| bad("must be an integer"));
            match k.as_str() {
                "mode" => {
                    o.mode = Some(match v.to_ascii_lowercase().as_str() {
                        "auto" => ClutchMode::Auto,
                        "never" => ClutchMode::Never,
                        "always" => ClutchMode::Always,
                        _ => return Err(bad("must be auto, never or always")),
                    })
                }
                "threshold" => o.threshold = Some(number()?),
                "percentile" => o.percentile = Some(number()?),
                "num_candidates" => o.num_candidates = integer()?,
                "num_steps" => o.num_steps = integer()?,
                "selector" => {
                    o.selector = match v.to_ascii_lowercase().as_str() {
                        "default" => Selector::Default,
                        "critic" => Selector::Critic,
                        "medoid" => Selector::Medoid,
                        _ => return Err(bad("must be default, critic or medoid")),
                    }
                }
                "symmetric" => {
                    o.symmetric = match v.as_str() {
                        "true" | "1" => true,
                        "false" | "0" => false,
                        _ => return Err(bad("must be true or false")),
                    }
                }
                "seed" => c.seed = Some(v.parse().map_err(|_| bad("must be an integer"))?),
                _ => {
                    return Err(format!(
                        "unknown query key `{k}` (known: mode, threshold, percentile, \
                         num_candidates, num_steps, selector, symmetric, seed)"
                    ))
                }
            }
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::engine::{ClutchMode, Field, FieldNames};
    use crate::openpi::mapping::{parse_camera_override, OpenpiOptions, Preset};
    use crate::openpi::names::OpenpiNames;

    #[test]
    fn overrides_replace_the_preset_and_query_sets_the_clutch() {
        let o = OpenpiOptions {
            preset: Preset::Libero,
            cameras: vec![("top".into(), "left_wrist_0_rgb".into())],
            state: vec!["qpos".into()],
            prompt: Some("task".into()),
        };
        let m = o.mapping();
        assert_eq!(
            m.cameras,
            vec![("top".into(), Some("left_wrist_0_rgb".into()))]
        );
        assert_eq!(m.state, vec!["qpos".to_string()]);
        assert_eq!(m.prompt, "task");
        assert_eq!(
            parse_camera_override("a/b=cam").unwrap(),
            ("a/b".into(), "cam".into())
        );
        assert!(parse_camera_override("nope").is_err());

        let q: HashMap<String, String> = [
            ("mode", "always"),
            ("percentile", "80"),
            ("num_candidates", "8"),
            ("seed", "3"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let c = ConnClutch::from_query(&q).unwrap();
        assert_eq!(c.options.mode, Some(ClutchMode::Always));
        assert_eq!(c.options.percentile, Some(80.0));
        assert_eq!(c.options.num_candidates, 8);
        assert_eq!(c.seed, Some(3));
        assert_eq!(
            ConnClutch::from_query(&HashMap::new())
                .unwrap()
                .options
                .mode,
            None
        );
        for bad in [("mode", "sometimes"), ("num_candidates", "x"), ("x", "1")] {
            let q = HashMap::from([(bad.0.to_string(), bad.1.to_string())]);
            assert!(ConnClutch::from_query(&q).is_err(), "{bad:?}");
        }
        // Range rules are the engine's, naming the query key.
        let names = OpenpiNames::default();
        assert_eq!(names.name(Field::NumCandidates), "query num_candidates");
    }
}
