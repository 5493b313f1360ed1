fn main() {
    print!("{}", protocol::services::trs_table_markdown());
}
