fn main() -> std::process::ExitCode {
    material_transfer::cli::main()
}
