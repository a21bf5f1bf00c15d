fn main() {
    ptn_build::link_native_rpaths();
    // `ptn --version` names the commit.
    ptn_build::embed_commit();
}
