#!/usr/bin/env python3
"""boto3 as the independent side of the object-store tests (tests/stage_one/cluster.rs).

    s3_tool.py ENDPOINT mkbucket BUCKET
    s3_tool.py ENDPOINT ls BUCKET PREFIX          -> {"key": size, ...}
    s3_tool.py ENDPOINT put BUCKET KEY FILE        (unconditional)
    s3_tool.py ENDPOINT get BUCKET KEY FILE
Prints one JSON object.
"""
import json, sys

import boto3

endpoint, cmd, *args = sys.argv[1:]
s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test",
                  region_name="us-east-1")
if cmd == "mkbucket":
    s3.create_bucket(Bucket=args[0])
    print(json.dumps({"bucket": args[0]}))
elif cmd == "ls":
    bucket, prefix = args
    out = {}
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        for o in page.get("Contents", []):
            out[o["Key"]] = o["Size"]
    print(json.dumps(out))
elif cmd == "put":
    bucket, key, path = args
    s3.put_object(Bucket=bucket, Key=key, Body=open(path, "rb").read())
    print(json.dumps({"key": key}))
elif cmd == "get":
    bucket, key, path = args
    open(path, "wb").write(s3.get_object(Bucket=bucket, Key=key)["Body"].read())
    print(json.dumps({"key": key}))
else:
    sys.exit(f"unknown command {cmd}")
