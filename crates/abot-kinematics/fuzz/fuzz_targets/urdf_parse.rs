#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    abot_kinematics::urdf::fuzz_one(data);
});
