//! The simulated GelSight Mini: where the gel meets the objects ([`touch`]) and what its camera
//! then sees ([`taxim`]), plus the image operations both need ([`image`]) and the calibration's
//! file format ([`npy`]).

pub mod image;
pub mod npy;
pub mod taxim;
pub mod touch;
