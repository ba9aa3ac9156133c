//! Third-party file decoders that panic on some damaged files instead of failing (the parquet
//! crate's RLE and thrift decoders, npyz's shape product): their panics become the file's error,
//! so a damaged data file is refused naming the file, as any other bad input is.

/// Runs `decode`; a panic inside it becomes `on_panic(the panic's message)`. Nothing `decode`
/// built survives a panic, so unwind safety holds for what the caller sees.
pub(crate) fn refuse_panics<T, E>(
    decode: impl FnOnce() -> Result<T, E>,
    on_panic: impl FnOnce(String) -> E,
) -> Result<T, E> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(on_panic(message))
    })
}

#[cfg(test)]
mod tests {
    use super::refuse_panics;

    #[test]
    fn a_panic_becomes_the_error_and_a_result_passes() {
        let failed: Result<u8, String> = refuse_panics(
            || panic!("index 2 out of range"),
            |m| format!("damaged: {m}"),
        );
        assert_eq!(failed, Err("damaged: index 2 out of range".into()));
        let formatted: Result<u8, String> =
            refuse_panics(|| panic!("{} values", 3), |m| format!("damaged: {m}"));
        assert_eq!(formatted, Err("damaged: 3 values".into()));
        assert_eq!(refuse_panics(|| Ok::<u8, String>(7), |m| m), Ok(7));
        assert_eq!(
            refuse_panics(|| Err::<u8, String>("bad".into()), |m| m),
            Err("bad".into())
        );
    }
}
