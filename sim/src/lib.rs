//! modar-sim: MuJoCo bimanual tasks, scripted experts, demonstration recording and
//! closed-loop rollouts. Built in the simulator issue; empty until then.
