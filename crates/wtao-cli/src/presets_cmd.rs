//! `wtao presets [--show NAME]`: list the built-in systems, or print one's TOML to start a file from.

use wtao::config::presets;

/// The text `wtao presets [--show NAME]` prints: with `show`, the preset's TOML exactly as embedded
/// (comments and citations included, so it parses back to the same system); without, one line per preset
/// with its name and description, then a hint.
pub fn run(show: Option<&str>) -> Result<String, wtao::Error> {
    if let Some(name) = show {
        return Ok(presets::toml(name)?.to_string());
    }
    let names = presets::names();
    let width = names.iter().map(|n| n.len()).max().unwrap_or(0);
    let mut out = String::new();
    for name in names {
        let cfg = presets::get(name)?;
        out.push_str(&format!("{name:<width$}  {}\n", cfg.description));
    }
    out.push_str("\nwtao presets --show NAME prints a preset's TOML; edit it and pass it with --config FILE.\n");
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_names_every_preset_with_its_description() {
        let text = run(None).unwrap();
        for name in presets::names() {
            let line = text
                .lines()
                .find(|l| l.starts_with(name))
                .unwrap_or_else(|| panic!("{text}"));
            assert!(line.len() > name.len() + 10, "{line}");
        }
    }

    #[test]
    fn show_round_trips_through_the_parser() {
        for name in presets::names() {
            let shown = run(Some(name)).unwrap();
            let parsed = wtao::config::SystemConfig::from_toml_str(&shown, "shown.toml").unwrap();
            assert_eq!(parsed, presets::get(name).unwrap());
        }
    }

    #[test]
    fn show_of_an_unknown_name_lists_the_presets() {
        let e = run(Some("nope")).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("shaneao"), "{e}");
    }
}
