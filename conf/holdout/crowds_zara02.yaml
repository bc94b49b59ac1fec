# @package data.files
# UCY leave-one-file-out (data=ucy): test on crowds_zara02.txt, validate on uni_examples.txt (the
# operating point and the best checkpoint), train on the other four.
train: [crowds_zara01.txt, crowds_zara03.txt, students001.txt, students003.txt]
val: [uni_examples.txt]
test: [crowds_zara02.txt]
