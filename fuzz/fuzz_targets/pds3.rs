//! Any bytes given to the PDS3 reader (attached label) give a raster or an
//! error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = marsloc_core::io::pds3::decode_attached(data, 1 << 20);
    // The label parser alone, on text that need not start with PDS_VERSION_ID.
    let text = String::from_utf8_lossy(data);
    if let Ok(label) = marsloc_core::io::pds3::Label::parse(&text) {
        let _ = label.image_pointer();
    }
});
