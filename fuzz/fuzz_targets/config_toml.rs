//! Any text as a system description: parsed and validated, an error or a system, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    if let Ok(cfg) = wtao::config::SystemConfig::from_toml_str(text, "fuzz.toml") {
        // What parses must serialise and parse back to the same system.
        let again = cfg.to_toml().expect("a parsed system serialises");
        let back = wtao::config::SystemConfig::from_toml_str(&again, "again.toml")
            .expect("a serialised system parses");
        assert_eq!(cfg, back);
    }
});
