//! Randomised decoder tests (run in CI; the cargo-fuzz targets in
//! `server/fuzz/` push the same decoders much further, off CI). Arbitrary
//! bytes and mutated valid messages, cut into the pieces the framers ask
//! for, must give a message or a typed error, never a panic, and a framer
//! must never ask for more than its limits allow.

use e3pose_server::bridge::erti::{ErtiFramer, ErtiLimits};
use e3pose_server::bridge::mrd::{MrdFramer, MrdLimits, MrdMessage};
use proptest::prelude::*;

const ERTI_LIMITS: ErtiLimits = ErtiLimits {
    max_voxels: 1 << 16,
    max_pixel_bytes: 1 << 18,
};
const MRD_LIMITS: MrdLimits = MrdLimits {
    max_text_bytes: 1 << 12,
    max_image_bytes: 1 << 18,
    max_voxels: 1 << 16,
};

fn run_erti(bytes: &[u8]) {
    let mut f = ErtiFramer::new(ERTI_LIMITS);
    let mut at = 0;
    loop {
        let n = f.wanted();
        assert!(n as u64 <= ERTI_LIMITS.max_pixel_bytes.max(616));
        let Some(chunk) = bytes.get(at..at + n) else {
            return;
        };
        at += n;
        match f.advance(chunk) {
            Ok(Some(img)) => {
                let _ = img.volume();
                f = ErtiFramer::new(ERTI_LIMITS);
            }
            Ok(None) => {}
            Err(_) => return,
        }
    }
}

fn run_mrd(bytes: &[u8]) {
    let mut f = MrdFramer::new(MRD_LIMITS);
    let mut at = 0;
    loop {
        let n = f.wanted();
        assert!(
            n as u64
                <= MRD_LIMITS
                    .max_image_bytes
                    .max(MRD_LIMITS.max_text_bytes)
                    .max(1024)
        );
        let Some(chunk) = bytes.get(at..at + n) else {
            return;
        };
        at += n;
        match f.advance(chunk) {
            Ok(Some(MrdMessage::Image(img))) => {
                let _ = img.volume();
            }
            Ok(_) => {}
            Err(_) => return,
        }
    }
}

fn valid_erti() -> Vec<u8> {
    use e3pose_client_sim::bridge_client::erti::{ErtiOptions, encode_image};
    let g = e3pose_core::Grid::centred(
        [5, 4, 3],
        &e3pose_core::nalgebra::Matrix3::identity(),
        [2.0; 3],
        e3pose_core::nalgebra::Point3::origin(),
    )
    .expect("grid");
    let v = e3pose_core::Volume::from_grid(g, (0..60).map(|x| x as f32).collect()).expect("vol");
    let mut out = encode_image(
        &v,
        "s",
        1,
        ErtiOptions {
            pre_header: true,
            mosaic: false,
        },
    )
    .expect("encode");
    out.extend(
        encode_image(
            &v,
            "s",
            2,
            ErtiOptions {
                pre_header: false,
                mosaic: true,
            },
        )
        .expect("encode"),
    );
    out
}

fn valid_mrd() -> Vec<u8> {
    let g = e3pose_core::Grid::centred(
        [5, 4, 3],
        &e3pose_core::nalgebra::Matrix3::identity(),
        [2.0; 3],
        e3pose_core::nalgebra::Point3::origin(),
    )
    .expect("grid");
    let v = e3pose_core::Volume::from_grid(g, (0..60).map(|x| x as f32).collect()).expect("vol");
    let mut out = vec![5, 0, 3, 0, 0, 0, b'a', b'b', b'c'];
    out.extend(e3pose_client_sim::bridge_client::mrd::encode_image(&v, 0).expect("encode"));
    out.extend([4, 0]);
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn erti_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        run_erti(&bytes);
    }

    #[test]
    fn erti_mutated_messages(flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>()) {
        let mut b = valid_erti();
        for (at, v) in flips {
            let n = b.len();
            b[at % n] = v;
        }
        let n = b.len();
        b.truncate(cut % (n + 1));
        run_erti(&b);
    }

    #[test]
    fn mrd_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        run_mrd(&bytes);
    }

    #[test]
    fn mrd_mutated_messages(flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>()) {
        let mut b = valid_mrd();
        for (at, v) in flips {
            let n = b.len();
            b[at % n] = v;
        }
        let n = b.len();
        b.truncate(cut % (n + 1));
        run_mrd(&b);
    }
}

#[test]
fn the_unmutated_messages_decode() {
    let b = valid_mrd();
    let mut f = MrdFramer::new(MRD_LIMITS);
    let (mut at, mut images) = (0, 0);
    while at < b.len() {
        let n = f.wanted();
        if let Some(MrdMessage::Image(img)) = f.advance(&b[at..at + n]).expect("valid") {
            img.volume().expect("navigator");
            images += 1;
        }
        at += n;
    }
    assert_eq!(images, 1);
    let b = valid_erti();
    let mut f = ErtiFramer::new(ERTI_LIMITS);
    let (mut at, mut images) = (0, 0);
    while at < b.len() {
        let n = f.wanted();
        if let Some(img) = f.advance(&b[at..at + n]).expect("valid") {
            img.volume().expect("volume");
            images += 1;
            f = ErtiFramer::new(ERTI_LIMITS);
        }
        at += n;
    }
    assert_eq!(images, 2);
}
