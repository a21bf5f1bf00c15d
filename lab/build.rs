fn main() {
    ptn_build::link_native_rpaths();
}
