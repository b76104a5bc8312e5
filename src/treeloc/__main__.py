from treeloc._entry import main

raise SystemExit(main())
