//! Any bytes through the frame decoder: the plain and the COBS decoder and the stream accumulator never
//! panic, and every frame that decodes re-encodes to a frame that decodes to the same value.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rsu_runtime::message::{FrameAccumulator, MAX_COBS_FRAME_LEN, decode_cobs_frame, decode_frame, encode_cobs_frame};

fn round_trips(frame: &rsu_runtime::message::Frame) {
    let mut buf = [0u8; MAX_COBS_FRAME_LEN];
    let encoded = encode_cobs_frame(frame, None, &mut buf).expect("a decoded frame re-encodes");
    let again = decode_cobs_frame(encoded).expect("a re-encoded frame decodes");
    assert_eq!(&again.frame, frame);
}

fuzz_target!(|data: &[u8]| {
    if let Ok(decoded) = decode_frame(data) {
        round_trips(&decoded.frame);
    }
    let mut copy = data.to_vec();
    if let Ok(decoded) = decode_cobs_frame(&mut copy) {
        round_trips(&decoded.frame);
    }
    let mut accumulator = FrameAccumulator::<MAX_COBS_FRAME_LEN>::new();
    for chunk in data.chunks(7) {
        accumulator.feed(chunk, |result| {
            if let Ok(decoded) = result {
                round_trips(&decoded.frame);
            }
        });
    }
});
