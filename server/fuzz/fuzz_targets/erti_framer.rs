//! Fuzzes the ERTI image framer and the image → volume step: bytes cut into
//! the pieces the framer asks for, as the listener does.
#![no_main]

use e3pose_server::bridge::erti::{ErtiFramer, ErtiLimits};
use libfuzzer_sys::fuzz_target;

const LIMITS: ErtiLimits = ErtiLimits {
    max_voxels: 1 << 16,
    max_pixel_bytes: 1 << 18,
};

fuzz_target!(|data: &[u8]| {
    let mut f = ErtiFramer::new(LIMITS);
    let mut at = 0;
    loop {
        let n = f.wanted();
        assert!(n as u64 <= LIMITS.max_pixel_bytes.max(616));
        let Some(chunk) = data.get(at..at + n) else { return };
        at += n;
        match f.advance(chunk) {
            Ok(Some(img)) => {
                let _ = img.volume();
            }
            Ok(None) => {}
            Err(_) => return,
        }
    }
});
