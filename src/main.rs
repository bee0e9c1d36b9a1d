fn main() {
    std::process::exit(ewam::commands::main());
}
