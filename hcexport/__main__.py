from hcexport.cli import main

raise SystemExit(main())
