//! The checked-in `include/srcloc.h` must be what cbindgen makes of `src/lib.rs` now.

use std::path::Path;

#[test]
fn checked_in_header_is_current() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    // From the crate root, whose `mod` items cbindgen follows: no `cargo metadata` run, so
    // the test works offline and fast.
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen parses src/");
    let mut generated = Vec::new();
    bindings.write(&mut generated);
    let path = dir.join("include/srcloc.h");
    if std::env::var_os("SRCLOC_BLESS_HEADER").is_some() {
        let tmp = path.with_extension("h.tmp");
        std::fs::write(&tmp, &generated).unwrap();
        std::fs::rename(&tmp, &path).unwrap();
    }
    let checked_in = std::fs::read(&path).unwrap_or_default();
    assert!(
        checked_in == generated,
        "{} is stale; regenerate it with \
         `SRCLOC_BLESS_HEADER=1 cargo test -p srcloc_capi --test header` and commit it",
        path.display()
    );
}
