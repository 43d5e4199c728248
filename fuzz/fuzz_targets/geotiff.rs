//! Any bytes given to the GeoTIFF reader give a raster or an error, never a
//! panic, a hang or an allocation beyond the cell limit.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((raster, _)) = marsloc_core::io::geotiff::decode(data, 1 << 20) {
        // Whatever was read must survive a write and a re-read.
        let bytes = marsloc_core::io::geotiff::encode(&raster).expect("encode a decoded raster");
        let (back, _) = marsloc_core::io::geotiff::decode(&bytes, 1 << 20).expect("re-read our own output");
        assert_eq!(back.width(), raster.width());
        assert_eq!(back.height(), raster.height());
    }
});
