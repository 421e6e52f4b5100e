fn main() {
    let args: Vec<String> = std::env::args().collect();
    act_rs::write_reach_dataset(std::path::Path::new(&args[1]), args[2].parse().unwrap(), args[3].parse().unwrap()).unwrap();
}
