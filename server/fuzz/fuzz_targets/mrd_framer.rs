//! Fuzzes the MRD stream framer and the image → volume geometry step.
#![no_main]

use e3pose_server::bridge::mrd::{MrdFramer, MrdLimits, MrdMessage};
use libfuzzer_sys::fuzz_target;

const LIMITS: MrdLimits = MrdLimits {
    max_text_bytes: 1 << 12,
    max_image_bytes: 1 << 18,
    max_voxels: 1 << 16,
};

fuzz_target!(|data: &[u8]| {
    let mut f = MrdFramer::new(LIMITS);
    let mut at = 0;
    loop {
        let n = f.wanted();
        let Some(chunk) = data.get(at..at + n) else { return };
        at += n;
        match f.advance(chunk) {
            Ok(Some(MrdMessage::Image(img))) => {
                let _ = img.volume();
            }
            Ok(_) => {}
            Err(_) => return,
        }
    }
});
