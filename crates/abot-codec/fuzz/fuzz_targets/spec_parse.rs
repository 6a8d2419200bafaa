//! Parses arbitrary text as an action spec (TOML or JSON, by the first byte) and validates it:
//! never a panic, and a valid spec survives a round trip through both formats.

#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    abot_codec::spec::fuzz_one(data);
});
