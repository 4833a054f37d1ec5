# There: source this from the repo root. It links kernels/ and bindings/ into plgslam/ (as the
# installed package lays them out; the links are git-ignored) and puts the wheels on the path.
ln -sfn ../kernels plgslam/kernels && ln -sfn ../bindings plgslam/bindings
export PYTHONPATH=$PWD:/root/site${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
