//! The services' codec: prost's, except that a message which does not decode is refused as
//! `INVALID_ARGUMENT` with the message type it was meant to be, where prost's codec (after
//! gRPC's table of library-generated codes) answers `INTERNAL`. Bytes that are no valid
//! message are the sender's error, not the receiver's, and the learner counts a segment that
//! does not decode among its refused ones: a transport failure never carries this code.

use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

/// The codec of every generated client and server (`codec_path` in `build.rs`).
#[derive(Debug, Clone)]
pub struct ProtoCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for ProtoCodec<T, U> {
    fn default() -> Self {
        ProtoCodec(PhantomData)
    }
}

impl<T, U> Codec for ProtoCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = CheckedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        CheckedDecoder(ProstCodec::<T, U>::raw_decoder(BufferSettings::default()))
    }
}

/// prost's decoder with its failure restated (see the module's doc).
#[derive(Debug)]
pub struct CheckedDecoder<U>(ProstDecoder<U>);

impl<U: Message + Default> Decoder for CheckedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.0.decode(buf).map_err(|status| {
            let name = std::any::type_name::<U>()
                .rsplit("::")
                .next()
                .unwrap_or("?");
            Status::invalid_argument(format!(
                "the message does not decode as a ptn.v1.{name}: {}",
                status.message()
            ))
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}

/// Whether an error a request stream yields was caused by the sender's bytes (a message that
/// does not decode, one over the size limit, a frame whose compression flag is not one this
/// server accepts, or a stream the sender ended inside a frame) rather than by its transport
/// (a reset, a dropped connection). gRPC has tonic answer a bad compression flag and a cut
/// frame with `INTERNAL`, a code transport failures also carry, so those cases are told
/// apart by tonic's own wording of them.
pub fn is_the_senders_fault(status: &Status) -> bool {
    match status.code() {
        tonic::Code::InvalidArgument | tonic::Code::OutOfRange => true,
        tonic::Code::Internal => {
            let message = status.message();
            message.starts_with("protocol error: received message with")
                || message.starts_with("Unexpected EOF decoding stream")
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_errors_of_the_senders_bytes_are_the_senders_fault() {
        let theirs = [
            Status::invalid_argument("the message does not decode as a ptn.v1.Segment"),
            Status::out_of_range("Error, decoded message length too large"),
            Status::internal(
                "protocol error: received message with invalid compression flag: 2 (valid \
                 flags are 0 and 1), while sending request",
            ),
            Status::internal("Unexpected EOF decoding stream."),
        ];
        let transport = [
            Status::internal("h2 protocol error: stream reset"),
            Status::cancelled("the client went away"),
            Status::unknown("error reading a body from connection"),
        ];
        assert!(theirs.iter().all(is_the_senders_fault));
        assert!(!transport.iter().any(is_the_senders_fault));
    }
}
