fn main() {
    ptn_build::link_native_rpaths();
    // The grid records the commit beside every run it trains.
    ptn_build::embed_commit();
}
