//! The ERTI header layout checked against a C compiler: a tiny program
//! with the `RtExternalImageInfo` field list prints sizeof and every
//! offsetof, and they must equal the codec's table. Skipped (with a note)
//! where no `cc` is installed; CI installs build-essential.

use e3pose_server::bridge::erti::{HEADER_SIZE, field};

const C_SOURCE: &str = r#"
#include <stdio.h>
#include <stddef.h>
#include <stdbool.h>
struct RtExternalImageInfo {
  char magic[5]; int headerVersion; char seriesUID[64]; char scanType[64];
  char imageType[16]; char note[256]; char dataType[16]; bool isLittleEndian;
  bool isMosaic; double pixelSpacingReadMM; double pixelSpacingPhaseMM;
  double pixelSpacingSliceMM; double sliceGapMM; int numPixelsRead;
  int numPixelsPhase; int numSlices; float voxelToWorldMatrix[16];
  int repetitionTimeMS; int repetitionDelayMS; int currentTR; int totalTR;
  bool isMotionCorrected; char mcOrder[5]; double mcTranslationXMM;
  double mcTranslationYMM; double mcTranslationZMM; double mcRotationXRAD;
  double mcRotationYRAD; double mcRotationZRAD;
};
#define F(name) printf(#name " %zu %zu\n", offsetof(struct RtExternalImageInfo, name), sizeof(((struct RtExternalImageInfo *)0)->name));
int main(void) {
  F(magic) F(headerVersion) F(seriesUID) F(scanType) F(imageType) F(note) F(dataType)
  F(isLittleEndian) F(isMosaic) F(pixelSpacingReadMM) F(pixelSpacingPhaseMM)
  F(pixelSpacingSliceMM) F(sliceGapMM) F(numPixelsRead) F(numPixelsPhase) F(numSlices)
  F(voxelToWorldMatrix) F(repetitionTimeMS) F(repetitionDelayMS) F(currentTR) F(totalTR)
  F(isMotionCorrected) F(mcOrder) F(mcTranslationXMM) F(mcTranslationYMM)
  F(mcTranslationZMM) F(mcRotationXRAD) F(mcRotationYRAD) F(mcRotationZRAD)
  printf("<end> %zu 0\n", sizeof(struct RtExternalImageInfo));
  return 0;
}
"#;

#[test]
fn erti_header_matches_what_a_c_compiler_lays_out() {
    if !cfg!(all(target_arch = "x86_64", target_os = "linux")) {
        return; // the protocol's layout is x86-64's
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let src = dir.path().join("layout.c");
    let exe = dir.path().join("layout");
    std::fs::write(&src, C_SOURCE).expect("write C");
    let built = std::process::Command::new("cc")
        .arg("-std=c11")
        .arg("-o")
        .arg(&exe)
        .arg(&src)
        .status();
    match built {
        // CI installs a C compiler (.ci/run: build-essential): there, a
        // missing one is a broken machine, not a reason to pass.
        Err(e) if std::env::var_os("CI").is_some() => {
            panic!("no C compiler under CI ({e}): the layout check cannot run")
        }
        Err(e) => {
            eprintln!("note: no C compiler ({e}); layout checked by the unit tests only");
            return;
        }
        Ok(s) => assert!(s.success(), "cc failed on the layout program"),
    }
    let out = std::process::Command::new(&exe)
        .output()
        .expect("run layout");
    let text = String::from_utf8(out.stdout).expect("utf8");
    let c: Vec<(String, usize, usize)> = text
        .lines()
        .map(|l| {
            let p: Vec<&str> = l.split(' ').collect();
            (
                p[0].to_string(),
                p[1].parse().expect("offset"),
                p[2].parse().expect("size"),
            )
        })
        .collect();
    let rust: Vec<(String, usize, usize)> = field::ALL
        .iter()
        .map(|(n, o, s)| (n.to_string(), *o, *s))
        .collect();
    assert_eq!(c, rust);
    assert_eq!(c.last().map(|r| r.1), Some(HEADER_SIZE));
}
