from qrts_swarm.cli.main import main

main()
