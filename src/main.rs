fn main() {
    std::process::exit(ewam::cli::main());
}
