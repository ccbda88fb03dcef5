"""Hand crop + PointNet++ grasp classification (onnxruntime): depth + body frames in, one GraspEstimate per tracked hand out."""
