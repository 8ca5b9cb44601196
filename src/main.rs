fn main() -> std::process::ExitCode {
    material_transfer::config::main()
}
