from forcetrace.cli import main

main()
