from mmctl._entry import main

main()
