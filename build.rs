//! Embeds the API contract: `proto/openapi.yaml` converted to JSON for `GET /openapi.json`, so
//! the served document is always the one the binary was built with (and a contract that does
//! not parse fails the build).

fn main() {
    println!("cargo:rerun-if-changed=proto/openapi.yaml");
    let yaml = std::fs::read_to_string("proto/openapi.yaml").expect("reading proto/openapi.yaml");
    let doc: serde_json::Value =
        serde_yaml::from_str(&yaml).expect("proto/openapi.yaml is not a valid YAML document");
    let out =
        std::path::Path::new(&std::env::var("OUT_DIR").expect("OUT_DIR")).join("openapi.json");
    std::fs::write(out, serde_json::to_vec(&doc).expect("JSON")).expect("writing openapi.json");
}
