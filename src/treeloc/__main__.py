from treeloc.cli import main

main()
