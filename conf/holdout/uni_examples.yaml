# @package data.files
# UCY leave-one-file-out (data=ucy): test on uni_examples.txt, validate on crowds_zara03.txt (the
# operating point and the best checkpoint), train on the other four.
train: [crowds_zara01.txt, crowds_zara02.txt, students001.txt, students003.txt]
val: [crowds_zara03.txt]
test: [uni_examples.txt]
