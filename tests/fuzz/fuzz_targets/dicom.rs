#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| voxwarp_fuzz::dicom(data));
