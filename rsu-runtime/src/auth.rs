//! Message authentication: HMAC-SHA256 tags, per-vehicle keys diversified from one master key, and a
//! separate operator key.
//!
//! Every vehicle `v` is provisioned with `k_v = HMAC-SHA256(master, "vehicle" ‖ id_le)`. The RSU holds only
//! the master key and re-derives `k_v` for each frame, so it needs no per-vehicle key store, and a vehicle
//! that leaks its key can impersonate only itself. The operator holds its own key; only frames under it may
//! change ω or the deployed policy. Tags are HMAC-SHA256 truncated to its leftmost 128 bits (the RFC 4868
//! truncation; a forgery still needs ~2¹²⁸ tries, one frame per try over the radio).
//!
//! Why a MAC and not Ed25519 signatures in the spirit of IEEE 1609.2: an RSU at `N_MAX` = 32 vehicles and
//! 10 Hz verifies 320 frames per second, and 200 in a flooded tick. Checking a report costs 7 SHA-256
//! compressions (2 to derive `k_v` from the cached master state, 5 for the tag), measured at 0.37 µs on
//! the x86-64 host (`cargo bench -p rsu-runtime --bench tick`, `auth/*`). An Ed25519 verification is a
//! double scalar multiplication: 71 µs on the same host (ed25519-dalek 2, measured once outside the tree),
//! ~190× the MAC. On a Cortex-M7 the MAC is tens of µs per report (*estimate*: software SHA-256 at a few
//! thousand cycles per block, 480 MHz), about 1 ms of the 100 ms tick at 32 vehicles; Ed25519 verification
//! on Cortex-M4/M7 class cores is in the millions of cycles (*estimate*: several ms each at 480 MHz), which
//! would not fit 32, let alone 200, verifications in a tick. The price of a MAC is that the RSU's master
//! key can forge any vehicle's reports: the RSU must be trusted (it is: its output moves the cars).
//!
//! Keys are configuration: [`KeySet::from_bytes`] reads the 64-byte key file format, [`KeySet::derive`]
//! expands a secret (simulation runs derive theirs from the run seed). No key is in this crate's source.

use hmac::digest::KeyInit;
use hmac::digest::generic_array::GenericArray;
use hmac::{Hmac, Mac};
use sha2::Sha256;

type HmacSha256 = Hmac<Sha256>;

/// Length of a key, bytes.
pub const KEY_LEN: usize = 32;
/// Length of a frame's authentication tag, bytes (HMAC-SHA256 truncated to 128 bits).
pub const TAG_LEN: usize = 16;
/// Length of the key file format read by [`KeySet::from_bytes`]: master key, then operator key.
pub const KEY_FILE_LEN: usize = 2 * KEY_LEN;

/// An authentication tag.
pub type Tag = [u8; TAG_LEN];

/// A 256-bit symmetric key. `Debug` does not print it.
#[derive(Clone)]
pub struct Key([u8; KEY_LEN]);

impl core::fmt::Debug for Key {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Key(..)")
    }
}

impl Key {
    /// A key from its bytes.
    pub const fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key's bytes (for provisioning a vehicle with its derived key).
    pub fn to_bytes(&self) -> [u8; KEY_LEN] {
        self.0
    }

    fn mac(&self) -> HmacSha256 {
        // HMAC pads a key shorter than the hash's 64-byte block with zeros; doing it here gives the same
        // MAC through the infallible `KeyInit::new` rather than the fallible `new_from_slice`.
        let mut block = [0u8; 64];
        block[..KEY_LEN].copy_from_slice(&self.0);
        <HmacSha256 as KeyInit>::new(GenericArray::from_slice(&block))
    }
}

/// The tag of `bytes` under `key`.
pub fn tag(key: &Key, bytes: &[u8]) -> Tag {
    let mut mac = key.mac();
    mac.update(bytes);
    truncate(mac)
}

/// Whether `tag` is the tag of `bytes` under `key`, compared in constant time (`subtle`, through
/// `Mac::verify_truncated_left`), so that timing does not leak how many leading tag bytes were right.
pub fn verify(key: &Key, bytes: &[u8], tag: &Tag) -> bool {
    let mut mac = key.mac();
    mac.update(bytes);
    mac.verify_truncated_left(tag).is_ok()
}

fn truncate(mac: HmacSha256) -> Tag {
    let full = mac.finalize().into_bytes();
    let mut out = [0u8; TAG_LEN];
    out.copy_from_slice(&full[..TAG_LEN]);
    out
}

/// Why a key file was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyError {
    /// The key material is not [`KEY_FILE_LEN`] bytes.
    Length {
        /// Bytes found.
        found: usize,
    },
    /// A key is all zeros: an unprovisioned (erased or blank) key store, not a key.
    Blank,
}

impl core::fmt::Display for KeyError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            KeyError::Length { found } => write!(f, "key file has {found} bytes, expected {KEY_FILE_LEN}"),
            KeyError::Blank => write!(f, "a key is all zeros (unprovisioned key store)"),
        }
    }
}

impl core::error::Error for KeyError {}

/// The RSU's keys: the master key the vehicle keys derive from, and the operator key.
#[derive(Clone)]
pub struct KeySet {
    /// HMAC state keyed with the master key, cloned per derivation: saves re-hashing the key blocks.
    master: HmacSha256,
    operator: Key,
}

impl core::fmt::Debug for KeySet {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("KeySet(..)")
    }
}

impl KeySet {
    /// A key set from the master and operator keys.
    pub fn new(master: &Key, operator: Key) -> Self {
        Self { master: master.mac(), operator }
    }

    /// Reads the key file format: 32 bytes of master key, then 32 bytes of operator key. Blank keys are
    /// refused, so an erased key store cannot silently become a known key.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, KeyError> {
        let (Some(master), Some(operator)) = (bytes.get(..KEY_LEN), bytes.get(KEY_LEN..KEY_FILE_LEN)) else {
            return Err(KeyError::Length { found: bytes.len() });
        };
        if bytes.len() != KEY_FILE_LEN {
            return Err(KeyError::Length { found: bytes.len() });
        }
        if master.iter().all(|&b| b == 0) || operator.iter().all(|&b| b == 0) {
            return Err(KeyError::Blank);
        }
        let mut m = [0u8; KEY_LEN];
        let mut o = [0u8; KEY_LEN];
        m.copy_from_slice(master);
        o.copy_from_slice(operator);
        Ok(Self::new(&Key(m), Key(o)))
    }

    /// Expands `secret` into a key set (`master = HMAC(secret, "rsu master")`, the operator's likewise).
    /// The keys are as strong as the secret: a simulation's run seed gives simulation keys only.
    pub fn derive(secret: &[u8]) -> Self {
        let expand = |label: &[u8]| {
            let mut mac = <HmacSha256 as KeyInit>::new_from_slice(secret)
                .unwrap_or_else(|_| <HmacSha256 as KeyInit>::new(&GenericArray::default()));
            mac.update(label);
            Key(mac.finalize().into_bytes().into())
        };
        Self::new(&expand(b"rsu master"), expand(b"rsu operator"))
    }

    /// The key of vehicle `id`: `HMAC(master, "vehicle" ‖ id as 4 little-endian bytes)`.
    pub fn vehicle_key(&self, id: u32) -> Key {
        let mut mac = self.master.clone();
        mac.update(b"vehicle");
        mac.update(&id.to_le_bytes());
        Key(mac.finalize().into_bytes().into())
    }

    /// The operator's key.
    pub fn operator_key(&self) -> &Key {
        &self.operator
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_verify_only_under_their_key_and_bytes() {
        let keys = KeySet::derive(b"test secret");
        let k1 = keys.vehicle_key(1);
        let t = tag(&k1, b"hello");
        assert!(verify(&k1, b"hello", &t));
        assert!(!verify(&k1, b"hellp", &t));
        assert!(!verify(&keys.vehicle_key(2), b"hello", &t));
        assert!(!verify(keys.operator_key(), b"hello", &t));
        let mut bad = t;
        bad[TAG_LEN - 1] ^= 1;
        assert!(!verify(&k1, b"hello", &bad));
    }

    #[test]
    fn hmac_matches_rfc_4231_case_2() {
        // RFC 4231 test case 2 (key "Jefe"), left 128 bits; our zero-padding of a short key is HMAC's own.
        let mut key = [0u8; KEY_LEN];
        key[..4].copy_from_slice(b"Jefe");
        let t = tag(&Key::from_bytes(key), b"what do ya want for nothing?");
        let expected = [0x5b, 0xdc, 0xc1, 0x46, 0xbf, 0x60, 0x75, 0x4e, 0x6a, 0x04, 0x24, 0x26, 0x08, 0x95, 0x75, 0xc7];
        assert_eq!(t, expected);
    }

    #[test]
    fn vehicle_keys_are_distinct_and_depend_on_the_master() {
        let a = KeySet::derive(b"a");
        let b = KeySet::derive(b"b");
        assert_ne!(a.vehicle_key(1).to_bytes(), a.vehicle_key(2).to_bytes());
        assert_ne!(a.vehicle_key(1).to_bytes(), b.vehicle_key(1).to_bytes());
        assert_ne!(a.operator_key().to_bytes(), b.operator_key().to_bytes());
        // The derivation is the documented one.
        let mut mac = a.master.clone();
        mac.update(b"vehicle\x07\x00\x00\x00");
        assert_eq!(a.vehicle_key(7).to_bytes(), <[u8; 32]>::from(mac.finalize().into_bytes()));
    }

    #[test]
    fn key_files_are_checked() {
        assert_eq!(KeySet::from_bytes(&[1; 63]).err(), Some(KeyError::Length { found: 63 }));
        assert_eq!(KeySet::from_bytes(&[1; 65]).err(), Some(KeyError::Length { found: 65 }));
        let mut blank = [1u8; KEY_FILE_LEN];
        blank[KEY_LEN..].fill(0);
        assert_eq!(KeySet::from_bytes(&blank).err(), Some(KeyError::Blank));
        let keys = KeySet::from_bytes(&[3; KEY_FILE_LEN]).unwrap();
        assert_eq!(keys.operator_key().to_bytes(), [3; KEY_LEN]);
        let mut shown = heapless::String::<32>::new();
        core::fmt::write(&mut shown, format_args!("{keys:?} {:?}", keys.operator_key())).unwrap();
        assert_eq!(shown, "KeySet(..) Key(..)");
    }
}
